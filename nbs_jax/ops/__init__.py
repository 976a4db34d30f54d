"""Pure array functions the model calls: the attention implementations."""
