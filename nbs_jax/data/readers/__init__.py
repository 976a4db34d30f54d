"""One reader per dataset family; open them by kind with `nbs_jax.data.open_source`.

Readers are imported lazily by the registry, so this package imports nothing.
"""
