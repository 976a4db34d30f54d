"""`nbs demo`: a tiny NBS trained from scratch on 2 CPU cores in ~15 minutes.

    nbs demo [--workdir DIR] [--minutes M]

Same code paths as a pod run (grain pipeline over the procedural source with
augmentation, Muon-AdamW with warmup + cosine, the train loop and its orbax
checkpoints, the eval runner, the Predictor); only the sizes are ours. Every
value below is our choice for learning fast on a CPU, not the paper's:

- Resolution 64x128 with 8-px patches: 8 x 16 = 128 tokens per view, 256 in
  the joint layers, so a step at batch 8 takes ~0.4 s on 2 cores. The paper's
  14-px patch at this size would leave 4 x 9 tokens, too coarse to place an
  edge.
- Width 128, 6 blocks, 4 heads of 32: 0.85 M encoder parameters (1.16 M with
  the decoder), small enough for ~1800 steps in the budget.
- Schedule (1, 3, 5): global attention from the second block on, alternating
  with local, instead of the paper's 7 local blocks first. Matching needs
  cross-view attention, and a model without DINOv2 features has nothing to
  gain from a long per-image stem.
- LayerScale starts at 1.0, not DINOv2's 1e-5: from scratch, blocks that
  start switched off only delay learning.
- One register token (the paper's 4 are for a 24-layer model).
- DPT decoder with 16 features (the paper's 256 would cost more than the
  encoder at this size; its full-resolution convolutions dominate the CPU
  step) and the encoder's blocks 1, 3, 4, 5 as its four inputs.
- The output is sigmoid * W with the paper's start at 5 % of W (6.4 px here,
  the training mean is 4.9 px).
- Disparities in [1, 16] px (`max_disp=16`), i.e. up to two patches. No
  disparity curriculum (`data.curriculum`): starting at 4 px did not speed up
  learning in earlier runs, and a growing cap makes the training loss rise
  while the model improves.
- Muon-AdamW at peak LR 1.5e-3 (10x the paper's: small model, small batch)
  with a short warmup, cosine to 10% of peak, no weight decay (the run is too
  short to overfit). 3e-3 reached 1.69 px where 1.5e-3 reached 1.60 (below).
- Augmentation as in the paper, except the right-image eraser boxes, scaled
  down to the small images (the paper's 50-100 px would cover them).

From-scratch options (all off in the paper's configs, which start from
DINOv2; `benchmarks/matching_ladder.py` measures them on graded data):

- `model.init.mimetic_qk=1.0`, `mimetic_vo=0.5`: attention starts as a
  softmax over token similarity, with a value path strong enough that what a
  left token reads from the right view reaches its residual stream.
- `model.init.pos_embed_std=1.0`, `view_embed_std=1.0`: at DINOv2's 0.02 the
  positional grid and the view embedding are 1.5 % of the patch embedding's
  output, so attention sees neither where a token is nor which view it is in.
- `model.rope`: 2D axial RoPE, so a joint layer's logits see the offset
  between a left token and a right one.
- `model.rope_values`: RoPE on values and outputs, so what a left token reads
  from the right view arrives rotated by the offset it read from. Without it
  the model has to learn disparity as the difference of two learnt absolute
  position codes, and that is the plateau the demo sat on: in 300 ladder
  steps on a plane shifted by 1-16 px (D1) the EPE went from 0.45 x the
  constant predictor's to 0.08 x, and in the demo's 1800 steps from 1.66 px
  to 1.29 px.
- `loss.attention_aux` (weight 1, decayed to 0 over the first 300 steps): a
  training aid that teaches one head per global block to attend from each
  left token to its ground-truth right token. It routes within ~200 steps
  (cross-entropy 5.0 -> 0.95); in run a the disparity loss only started to
  fall once the aid had decayed, so a short decay leaves more of the budget
  for learning to read the match out.
- None of them alone learns to match in 300 ladder steps on random-dot
  stereograms (D2): base 0.85 x the constant predictor's EPE, rope+mimetic
  0.85, aux 0.86, aux+pos 0.85; all four together 0.55.

What each change did to the demo (1800 steps, held-out EPE over all pixels;
constant 2.70 px, StereoSGBM 1.07 px):

- options off, LR 3e-3 (the previous demo): 2.51, flat from step 600 on;
- the four options, aux decay over 900 steps, LR 3e-3: 1.69 (run a);
- aux decay over 300 steps, LR 1.5e-3: 1.60 (run c);
- the same with crops at the renderer's native scale: the pipeline used to
  render at exactly 64x128 and upscale every sample by >= 1/16 to make room
  for its crop, so training never saw the held-out pairs' scale: 1.66
  (0.615 x the constant predictor);
- that config with `--minutes 60` (7200 steps): 0.74, below SGBM; the
  training L1 only dropped sharply after step ~2700, past this plan's 1800;
- batch 4 for 3600 steps (more updates, same samples): 2.24 at step 1200
  against 1.96 at the same number of samples, and 0.27 s a step (not half
  of batch 8's 0.42 s); stopped, not kept;
- `loss.attention_aux.final_weight=0.1` (a floor that keeps the taught head
  routing: its cross-entropy stays ~1.15 instead of climbing to ~2.5): 1.59,
  within the spread of two runs of one config (1.60 and 1.66), so not kept;
- `model.rope_values` on: 1.29 (0.478 x the constant predictor), the default;
  with `--minutes 60`: 0.64 (0.60 x SGBM's EPE; 1.07 already at step 2400,
  where the run without it was at 1.57).

The `demo` section is read by `nbs_jax.demo` only: `minutes` is the budget the
step count above was sized for (on 2 CPU cores). `--minutes M` rescales every
length (steps, warmup, curriculum, attention-aux decay, checkpoint and eval
intervals) by M / 15.
"""

from nbs_jax.config import ConfigDict, base_config
from nbs_jax.data import mixtures

H, W = 64, 128
MAX_DISP = 16


def get_config() -> ConfigDict:
    c = base_config()
    c.name = "demo_cpu"
    c.resolution = (H, W)

    c.model.size = "test"  # overridden by the explicit sizes below
    c.model.width, c.model.depth, c.model.num_heads, c.model.mlp_dim = 128, 6, 4, 256
    c.model.patch_size = 8
    c.model.pos_grid = 16  # the 8 x 16 token grid, resampled as usual
    c.model.num_registers = 1
    c.model.layerscale_init = 1.0
    c.model.attention_schedule = (1, 3, 5)
    c.model.decoder.features = 16
    c.model.decoder.out_channels = (32, 64, 96, 128)
    c.model.decoder.layers = (1, 3, 4, 5)
    # From-scratch options (benchmarks/matching_ladder.py; see the docstring).
    c.model.rope = True
    c.model.rope_values = True
    c.model.init.pos_embed_std = 1.0
    c.model.init.view_embed_std = 1.0
    c.model.init.mimetic_qk = 1.0
    c.model.init.mimetic_vo = 0.5
    c.loss.attention_aux.weight = 1.0
    c.loss.attention_aux.decay_steps = 300

    c.optim.peak_lr = 1.5e-3
    c.optim.warmup_steps = 50
    c.optim.total_steps = 1800
    c.optim.end_lr_ratio = 0.1
    c.optim.weight_decay = 0.0

    c.data.train = mixtures.synthetic(1_000_000, seed=0, max_disp=MAX_DISP)
    c.data.workers = 1  # one grain worker renders and augments beside the trainer
    c.data.shuffle_window = 1000
    c.data.augment.eraser_size = (8, 24)

    c.train.steps = 1800
    c.train.batch_size = 8
    c.train.log_every = 25
    c.train.tensorboard = True

    c.checkpoint.every = 300
    c.checkpoint.keep = 2

    c.eval.every = 600
    c.eval.samples = 64
    c.eval.batch_size = 16
    c.eval.data = f"synthetic:64@seed={c.eval.seed},h={H},w={W},max_disp={MAX_DISP}"

    c.demo = ConfigDict()
    c.demo.minutes = 15.0
    return c
