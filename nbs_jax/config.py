"""Python-file configs with strict command-line overrides.

A config is a Python file in `configs/` that defines `get_config()` and returns
an `ml_collections.ConfigDict`, usually by starting from `base_config()` and
changing a few values. Configs are locked after loading, so a misspelled key in
a file or in `--set a.b=value` is an error that names the key instead of a
silently ignored setting. Every checkpoint stores its config as JSON next to it.
"""

from __future__ import annotations

import ast
import difflib
import importlib.util
import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import ml_collections

from nbs_jax.errors import ConfigError

ConfigDict = ml_collections.ConfigDict

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def base_config() -> ConfigDict:
    """Every key a config may set, with defaults for the paper's ViT-L model.

    Sections belong to the module that reads them: `model` to `nbs_jax.model`,
    `loss` to `nbs_jax.losses`, `optim` to `nbs_jax.optim`, `data` to
    `nbs_jax.data`, `train`/`mesh`/`checkpoint` to `nbs_jax.train`.
    """
    c = ConfigDict()
    c.name = "nbs"
    c.seed = 0
    # (H, W) of the model's native input; both must be multiples of patch_size.
    c.resolution = (546, 966)

    c.model = ConfigDict()
    c.model.size = "L"  # one of nbs_jax.model.config.VIT_SIZES; width etc. follow from it
    # Non-zero values override the size's width/depth/heads/MLP width.
    c.model.width = 0
    c.model.depth = 0
    c.model.num_heads = 0
    c.model.mlp_dim = 0
    c.model.layerscale_init = 1e-5  # DINOv2's value
    c.model.patch_size = 14
    c.model.num_registers = 4
    c.model.pos_grid = 148  # learned square PE grid, resampled to the token grid
    # False: no learned grid, positions from RoPE alone (needs model.rope; from
    # scratch only: nbs_jax.model.from_scratch says when to use it).
    c.model.absolute_pos = True
    c.model.view_embedding = True  # learned left/right embedding (see model.py)
    # "nbs" (paper), "da3" (Depth Anything 3), "all_local", "all_global", or a
    # tuple of 0-based global layer indices.
    c.model.attention_schedule = "nbs"
    # nbs_jax.ops.attention.IMPLEMENTATIONS. "auto" is "xla" on TPU and GPU, and
    # on CPU the fastest exact one measured there (the fused kernel or "rows").
    c.model.attention = "auto"
    c.model.attention_block_size = 256  # key/query block for "blocked"; 256 is fastest on CPU
    # "blocked" only: rematerialise each query block in the backward pass, so
    # its key loop's carries are stored one query block at a time (10.4 GiB ->
    # 0.1 GiB per global ViT-L layer at 1932x1330) for one more attention
    # forward per step. Same outputs and gradients (nbs_jax.ops.attention).
    c.model.attention_remat_queries = False
    c.model.dtype = "float32"  # compute dtype; params stay float32
    c.model.remat = False  # rematerialise each transformer block
    # What remat keeps for the backward pass (nbs_jax.model.config.REMAT_POLICIES):
    # "nothing_saveable" (least memory), "dots_saveable" (every matmul output)
    # or "dots_with_no_batch_dims_saveable" (projections and MLP, not attention).
    c.model.remat_policy = "nothing_saveable"
    # Run the layers as one nn.scan over single blocks (nbs_jax.model.scan):
    # XLA compiles one block instead of 24, and keeps remat's barriers on
    # XLA:CPU. Stacked params get a leading 'layers' axis; checkpoints and
    # init_from convert between the two layouts.
    c.model.scan_layers = False
    # Options for training from scratch (nbs_jax.model.from_scratch); all off
    # in the paper's configs, which start from DINOv2.
    c.model.qk_norm = False  # LayerNorm with a learnable gain on q and k
    c.model.rope = False  # 2D axial RoPE on patch tokens' q and k
    c.model.rope_base = 100.0  # DINOv3's base, coordinates in [-1, 1]
    # With rope: rotate values by their key's position and outputs back by the
    # query's, so what a token reads carries the offset it read from.
    c.model.rope_values = False
    # Diagnostic baseline, not NBS: both views on channels into one patch embedding.
    c.model.early_fusion = False
    c.model.init = ConfigDict()
    # "normal" (DINOv2) | "sincos" (nbs_jax.model.from_scratch.sincos_grid)
    c.model.init.pos_embed = "normal"
    c.model.init.pos_embed_std = 0.02  # DINOv2's; ~1 makes positions visible from scratch
    c.model.init.view_embed_std = 0.02
    c.model.init.mimetic_qk = 0.0  # alpha: sum_h W_q^h W_k^hT = alpha I at init (0 = off)
    c.model.init.mimetic_vo = 0.0  # beta: sum_h W_v^h W_o^h = -beta I at init (0 = off)
    c.model.decoder = ConfigDict()
    c.model.decoder.features = 256
    # DINOv2/mmseg post-process channels: 351.8 M params in total for ViT-L,
    # the closest to the paper's 351.5 M (Depth-Anything-V2 uses 256,512,1024,1024).
    c.model.decoder.out_channels = (128, 256, 512, 1024)
    c.model.decoder.layers = ()  # 0-based encoder layers; () = default for the size
    # Initial normalised disparity; sigmoid(0) * W would start at W/2.
    c.model.decoder.init_disparity = 0.05
    # "positive": the paper's W * sigmoid(.), disparity in (0, W). "signed":
    # (1 + a) W sigmoid(.) - a W, in (-a W, W) with a = negative_range, for
    # verged rigs, crops and shifted principal points (losses and metrics then
    # count negative ground truth as valid). Same parameters either way.
    c.model.decoder.output = "positive"
    c.model.decoder.negative_range = 0.25  # a; read only by "signed"
    # Above this many output pixels (2048^2; 1932x1330 is 2.6 M) the DPT's
    # full-resolution tail runs in strips of tile_rows rows (nbs_jax.model.dpt), which
    # keeps 4K inference's peak down; 0 = never. Outputs agree to float rounding.
    c.model.decoder.tile_pixels = 4_194_304
    c.model.decoder.tile_rows = 128
    # Rematerialise the DPT's fusion blocks and untiled head, or each strip of
    # the tiled tail, in the backward pass (nbs_jax.model.dpt): same parameters,
    # outputs and gradients. Measured on XLA:CPU (README): the strips' remat
    # holds (4K, 16 sequence shards: 38.2 -> 27.2 GiB); untiled it saves
    # nothing there (1932x1330: 21.8 -> 23.1 GiB), not measured on GPU/TPU.
    c.model.decoder.remat = False
    # A second DPT output, a per-pixel log-scale s of the disparity's error,
    # trained by a Laplacian NLL beside the L1 (nbs_jax.losses, weight
    # loss.confidence_weight); the predictor turns it into a confidence in
    # [0, 1]. Off in the paper's configs (not in the paper, and a new head);
    # for models trained from scratch, e.g. the CPU demo, whose errors are
    # large enough for a ranking to matter.
    c.model.decoder.confidence = False
    # > 0: the head also reads this many channels of features of the left
    # image at full resolution (not in the paper; for models trained from
    # scratch whose disparity edges bleed: nbs_jax.model.dpt).
    c.model.decoder.image_guide = 0

    c.loss = ConfigDict()
    c.loss.gm_weight = 1.0  # paper: plain sum of L1 and gradient matching
    c.loss.gm_scales = 4
    # "per_image": each term is normalised by its own image's valid count (the
    # paper's formula per image), then averaged over images; "pooled": one
    # normalisation by the valid count of the whole batch.
    c.loss.reduction = "per_image"
    # Weight of the Laplacian NLL of the confidence head; read only when
    # model.decoder.confidence is on (then 0 leaves the head untrained).
    c.loss.confidence_weight = 1.0
    # A training aid for models without pretraining, never in the paper's
    # configs (nbs_jax.routing): cross-entropy of one head's attention per
    # global block against the ground-truth right tokens (STTR-style), added
    # with `weight` decayed linearly to 0 over `decay_steps` (0 = constant).
    c.loss.attention_aux = ConfigDict()
    c.loss.attention_aux.weight = 0.0  # 0 = off
    c.loss.attention_aux.decay_steps = 0
    # What the weight decays to (and then keeps). A floor keeps the taught head
    # routing after the decay; try it when a from-scratch model's aux
    # cross-entropy climbs back once the weight reaches 0.
    c.loss.attention_aux.final_weight = 0.0
    c.loss.attention_aux.head = 0

    # Read by nbs_jax.optim.build_optimizer.
    c.optim = ConfigDict()
    c.optim.optimizer = "muon_adamw"  # "muon_adamw" (paper) | "adamw" (everything on AdamW)
    c.optim.peak_lr = 1.46e-4  # paper
    c.optim.warmup_steps = 7000  # paper: linear warmup from 0
    c.optim.total_steps = 170_000  # paper, stage 1; the cosine ends here
    c.optim.end_lr_ratio = 0.0  # cosine floor / peak; the paper gives none
    c.optim.weight_decay = 0.05  # our choice (the paper gives none); kernels only
    c.optim.clip_norm = 1.0  # our choice; global gradient norm, <= 0 disables
    # ((path_prefix, multiplier), ...); the longest matching prefix wins, e.g.
    # (("encoder", 0.1),) for the paper's high-resolution stage.
    c.optim.lr_multipliers = ()
    c.optim.muon_on_convs = False  # decoder conv kernels on Muon too
    c.optim.muon = ConfigDict()
    c.optim.muon.beta = 0.95
    c.optim.muon.nesterov = True
    c.optim.muon.ns_steps = 5
    c.optim.muon.ns_dtype = "auto"  # "auto" (bf16 on accelerators, fp32 on CPU) | dtype name
    # "moonshot": rms_coeff * sqrt(max(fan_in, fan_out)), AdamW's LR carries over;
    # "keller": sqrt(max(1, fan_out / fan_in)), wants lr_scale ~ 0.02 / peak_lr.
    c.optim.muon.scale_rule = "moonshot"
    c.optim.muon.rms_coeff = 0.2
    c.optim.muon.lr_scale = 1.0  # Muon's LR / peak_lr
    c.optim.muon.bias_correction = False  # True: optax.contrib.muon's convention
    # Split Newton-Schulz over the mesh's devices (whole matrices, stacked by
    # shape): the same update, 1/N of the work per device (nbs_jax.optim.muon).
    c.optim.muon.distributed = True
    c.optim.adamw = ConfigDict()
    c.optim.adamw.b1 = 0.9
    c.optim.adamw.b2 = 0.95
    c.optim.adamw.eps = 1e-8

    # Read by nbs_jax.train.mesh / partitioning: the device mesh and the layout on it.
    c.mesh = ConfigDict()
    # Devices per slice along (data, fsdp, sequence, tensor); one may be -1 (the rest).
    # `sequence` > 1 shards the encoder's tokens (sequence parallelism,
    # nbs_jax.model.sequence_parallel); the batch is split over data and fsdp only.
    c.mesh.data = -1
    c.mesh.fsdp = 1
    c.mesh.sequence = 1
    c.mesh.tensor = 1
    # Slices (TPU multislice; processes elsewhere) along each axis; all 1 = one slice.
    c.mesh.dcn_data = 1
    c.mesh.dcn_fsdp = 1
    c.mesh.dcn_sequence = 1
    c.mesh.dcn_tensor = 1
    # Logical axes -> mesh axes: "auto" (the preset using every mesh axis > 1),
    # "dp", "fsdp", "tp", "fsdp_tp", or ((logical_axis, mesh_axes), ...).
    c.mesh.rules = "auto"
    # Under fsdp, a leaf that no rule shards gets its largest divisible axis
    # split if it has at least this many elements.
    c.mesh.fsdp_min_size = 2**16

    # Read by nbs_jax.train.loop.
    c.train = ConfigDict()
    c.train.steps = 170_000  # paper, stage 1: the run ends after this many steps
    # Global batch in stereo pairs. Our choice: the paper gives none (128 A100s, 1 each).
    c.train.batch_size = 128
    c.train.microbatches = 1  # gradient accumulation: batch_size / microbatches at a time
    c.train.log_every = 50  # steps between log records (stdout, JSONL, TensorBoard)
    c.train.progress_bar = True
    c.train.tensorboard = True
    # A step slower than this many times the median of recent steps is logged
    # as a straggler (0 = off). Steps are timed one behind, costing no overlap.
    c.train.straggler_factor = 3.0
    # "START:STOP": a jax.profiler trace of steps START..STOP in <workdir>/profile.
    c.train.profile = ""
    # Log every step's sample ids to <workdir>/sample_ids/ (audits the data order).
    c.train.log_sample_ids = False

    # Read by nbs_jax.train.loop: orbax CheckpointManager under <workdir>/checkpoints.
    c.checkpoint = ConfigDict()
    c.checkpoint.every = 1000  # steps between saves; the last step is always saved
    c.checkpoint.keep = 3  # keep the last N saves
    c.checkpoint.async_save = True

    # Read by nbs_jax.train.loop: periodic held-out evaluation (nbs_jax.eval.metrics).
    c.eval = ConfigDict()
    c.eval.every = 5000  # steps; 0 = never
    # A source spec for nbs_jax.data.open_source (resized to `resolution`), or
    # "" for procedural synthetic pairs at `resolution` with seed `eval.seed`.
    c.eval.data = ""
    c.eval.samples = 64  # the first N pairs of the source
    c.eval.batch_size = 8
    c.eval.seed = 1_000_003  # disjoint from training seeds

    # Read by nbs_jax.train.init_from: start from another checkpoint (moving
    # between stages); the optimizer state always starts fresh.
    c.init_from = ConfigDict()
    c.init_from.checkpoint = ""  # a workdir, checkpoint root or step dir; "" = random init
    c.init_from.parts = ()  # parameter path prefixes such as ("encoder",); () = all
    # A positional grid of another size is "resample"d (antialiased bicubic),
    # or refused with "exact".
    c.init_from.pos_embed = "resample"

    # Read by nbs_jax.data.pipeline. The global batch is train.batch_size; crops
    # are `resolution`; held-out evaluation data is the `eval` section.
    c.data = ConfigDict()
    # ((spec, weight), ...): specs for nbs_jax.data.open_source, weights are
    # relative. Presets: nbs_jax.data.mixtures (their weights are our choice).
    # A synthetic spec without h/w renders at `resolution`.
    c.data.train = (("synthetic:1000000@seed=0", 1.0),)
    c.data.seed = 0  # shuffling and augmentation
    c.data.workers = 2  # grain worker processes per host; 0 = in the main process
    c.data.threads = 1  # read threads per worker (or in the main process)
    c.data.prefetch = 2  # batches buffered per worker
    c.data.shuffle_window = 10_000  # the mixed stream is shuffled in windows of this many
    c.data.skip_bad = False  # replace undecodable samples (counted, logged) instead of failing
    c.data.augment = ConfigDict()  # nbs_jax.data.augment.AugmentParams
    c.data.augment.enabled = True  # False: only a random crop
    c.data.augment.photometric_prob = 1.0
    c.data.augment.brightness = 0.4  # paper (FoundationStereo's ranges)
    c.data.augment.contrast = 0.4
    c.data.augment.saturation = (0.0, 1.4)
    c.data.augment.hue = 0.5 / 3.141592653589793
    c.data.augment.gamma = (0.8, 1.2)  # our choice
    c.data.augment.asymmetric_prob = 0.2
    c.data.augment.eraser_prob = 0.5
    c.data.augment.eraser_boxes = (1, 2)
    c.data.augment.eraser_size = (50, 100)
    c.data.augment.spatial_prob = 1.0
    c.data.augment.scale = (-0.2, 0.4)  # log2
    c.data.augment.stretch = (-0.2, 0.2)  # log2, x and y independently
    c.data.augment.stretch_prob = 0.8
    c.data.augment.yjitter = 2  # px of vertical offset of the right crop
    c.data.augment.flip_prob = 0.0  # view-swapping flip; only samples with right disparity

    # Not type-safe, so a config file may write e.g. a tuple schedule over "nbs";
    # `--set` overrides are still type-checked by `_coerce`.
    return ConfigDict(c.to_dict(), type_safe=False)


def model_only_config(config: ConfigDict) -> ConfigDict:
    """The part of a config that fixes the network (for checkpoints and export)."""
    out = ConfigDict()
    out.resolution = config.resolution
    out.model = config.model
    return out


def _load_module(path: Path):
    spec = importlib.util.spec_from_file_location(f"nbs_config_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise ConfigError(f"cannot import config file {path}")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as e:  # a broken config file is user input
        raise ConfigError(f"error while executing config file {path}: {e!r}") from e
    return module


def resolve_config_path(path: str | Path) -> Path:
    """Accepts a path, or a bare name of a file in `configs/` (`nbs_vitl_966x546`)."""
    p = Path(path)
    candidates = [p, p.with_suffix(".py"), CONFIG_DIR / p, (CONFIG_DIR / p).with_suffix(".py")]
    for c in candidates:
        if c.is_file():
            return c
    known = sorted(f.stem for f in CONFIG_DIR.glob("*.py") if not f.stem.startswith("_"))
    raise ConfigError(f"config file not found: {path} (known configs: {', '.join(known)})")


def load_config(path: str | Path, overrides: Iterable[str] = ()) -> ConfigDict:
    """Loads `get_config()` from a config file and applies `a.b=value` overrides."""
    if str(path).endswith(".json"):
        return apply_overrides(load_config_json(path), overrides)
    file = resolve_config_path(path)
    module = _load_module(file)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"config file {file} defines no get_config()")
    try:
        config = module.get_config()
    except (AttributeError, KeyError) as e:  # a locked ConfigDict rejecting a key
        raise ConfigError(f"config file {file}: {e}") from e
    if not isinstance(config, ConfigDict):
        raise ConfigError(f"get_config() in {file} must return a ConfigDict")
    return apply_overrides(_strict(config), overrides)


def _strict(config: ConfigDict) -> ConfigDict:
    """Locked (unknown keys are errors) but not type-safe in ml_collections' sense:
    `_coerce` decides which type changes an override may make (e.g. a named
    attention schedule to a tuple of layers)."""
    out = ConfigDict(config.to_dict(), type_safe=False)
    out.lock()
    return out


def _parse_value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text  # bare strings: --set model.attention=blocked


def _coerce(key: str, old: Any, new: Any) -> Any:
    """Keeps a key's type stable so that `--set` cannot change its meaning."""
    if old is None or new is None:
        return new
    if isinstance(old, bool):
        if isinstance(new, bool):
            return new
        if isinstance(new, str) and new.lower() in ("true", "false"):
            return new.lower() == "true"
    elif isinstance(old, int) and isinstance(new, int) and not isinstance(new, bool):
        return new
    elif isinstance(old, float) and isinstance(new, (int, float)) and not isinstance(new, bool):
        return float(new)
    elif isinstance(old, str) and isinstance(new, str):
        return new
    elif isinstance(old, (tuple, list)) and isinstance(new, (tuple, list)):
        return tuple(new)
    elif isinstance(old, (tuple, list)) and isinstance(new, (int, float)) and not old:
        return (new,)
    elif isinstance(old, str) and isinstance(new, (tuple, list)):
        return tuple(new)  # e.g. attention_schedule="nbs" -> (7, 9, 11)
    elif isinstance(old, (tuple, list)) and isinstance(new, str):
        return new  # e.g. attention_schedule=(7, 9) -> "da3"
    raise ConfigError(
        f"--set {key}: expected a value like {old!r} ({type(old).__name__}), got {new!r}"
    )


def _lookup_error(config: ConfigDict, key: str, part: str) -> ConfigError:
    options = sorted(config.keys())
    close = difflib.get_close_matches(part, options, n=3)
    hint = f"; did you mean {', '.join(close)}?" if close else f"; valid keys: {', '.join(options)}"
    return ConfigError(f"unknown config key '{key}'{hint}")


def set_value(config: ConfigDict, key: str, value: Any) -> None:
    """Sets a dotted key that must already exist, coercing to its type."""
    *parents, leaf = key.split(".")
    node = config
    for i, part in enumerate(parents):
        if part not in node:
            raise _lookup_error(node, ".".join(parents[: i + 1]), part)
        node = node[part]
        if not isinstance(node, ConfigDict):
            raise ConfigError(
                f"config key '{'.'.join(parents[: i + 1])}' is a value, not a section"
            )
    if leaf not in node:
        raise _lookup_error(node, key, leaf)
    if isinstance(node[leaf], ConfigDict):
        raise ConfigError(f"config key '{key}' is a section; set one of its keys instead")
    with node.unlocked():
        node[leaf] = _coerce(key, node[leaf], value)


def apply_overrides(config: ConfigDict, overrides: Iterable[str]) -> ConfigDict:
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override '{item}' is not of the form key=value")
        key, text = item.split("=", 1)
        set_value(config, key.strip(), _parse_value(text.strip()))
    return config


def _to_jsonable(value: Any) -> Any:
    if isinstance(value, ConfigDict):
        return {k: _to_jsonable(v) for k, v in value.items()}
    if isinstance(value, dict):
        return {k: _to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (tuple, list)):
        return [_to_jsonable(v) for v in value]
    return value


def config_to_dict(config: ConfigDict) -> dict:
    return _to_jsonable(config)


def save_config(config: ConfigDict, path: str | Path) -> None:
    from nbs_jax.storage import run_path  # a local path or an object store's

    run_path(path).write_text(json.dumps(config_to_dict(config), indent=2, sort_keys=True))


def _from_jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return ConfigDict({k: _from_jsonable(v) for k, v in value.items()})
    if isinstance(value, list):
        return tuple(_from_jsonable(v) for v in value)
    return value


def config_from_dict(data: dict) -> ConfigDict:
    """Rebuilds a saved config on top of `base_config()`, so that configs saved by
    older versions gain new keys with their defaults."""
    config = base_config()
    _merge(config, _from_jsonable(data), prefix="")
    return _strict(config)


def _merge(dst: ConfigDict, src: ConfigDict, prefix: str) -> None:
    for key, value in src.items():
        name = f"{prefix}{key}"
        if key not in dst:
            with dst.unlocked():  # configs may add their own sections (e.g. stages)
                dst[key] = value
            continue
        if isinstance(dst[key], ConfigDict) and isinstance(value, ConfigDict):
            _merge(dst[key], value, prefix=f"{name}.")
        else:
            with dst.unlocked():
                dst[key] = value


def load_config_json(path: str | Path) -> ConfigDict:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file not found: {p}")
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ConfigError(f"config file {p} is not valid JSON: {e}") from e
    return _strict(config_from_dict(data))


def parse_resolution(text: str | Sequence[int]) -> tuple[int, int]:
    """'546x966' (H x W) or a pair -> (H, W)."""
    if isinstance(text, str):
        parts = text.lower().replace(",", "x").split("x")
        try:
            h, w = (int(p) for p in parts)
        except ValueError as e:
            raise ConfigError(f"resolution '{text}' is not of the form HxW") from e
    else:
        h, w = (int(v) for v in text)
    if h <= 0 or w <= 0:
        raise ConfigError(f"resolution must be positive, got {h}x{w}")
    return h, w
