import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from nbs_jax.config import base_config
from nbs_jax.data import SOURCES, pipeline
from nbs_jax.data.synthetic import SyntheticStereo
from nbs_jax.errors import CheckpointError, ConfigError, DataError


def tiny_config(**data):
    c = base_config()
    c.resolution = (24, 40)
    c.train.batch_size = 4
    c.data.workers = 0
    c.data.shuffle_window = 64
    c.data.train = (
        ("synthetic:500@seed=0,h=30,w=48", 2.0),
        ("synthetic:40@seed=9,h=28,w=44,max_disp=8", 1.0),
    )
    for k, v in data.items():
        c.data[k] = v
    return c


def take(it, n):
    return [next(it) for _ in range(n)]


def same(a, b):
    return all(np.array_equal(x[k], y[k]) for x, y in zip(a, b, strict=True) for k in x)


def test_batches_have_the_documented_format():
    it = pipeline.build_train_iterator(tiny_config())
    b = next(it)
    assert set(b) == set(pipeline.BATCH_KEYS)
    assert b["left"].shape == b["right"].shape == (4, 24, 40, 3) and b["left"].dtype == np.uint8
    assert b["disparity"].shape == (4, 24, 40) and b["disparity"].dtype == np.float32
    assert b["valid"].dtype == bool and b["valid"].any()
    assert (b["disparity"][~b["valid"]] == 0).all()


def test_deterministic_across_runs_and_seeded():
    a = take(pipeline.build_train_iterator(tiny_config()), 3)
    b = take(pipeline.build_train_iterator(tiny_config()), 3)
    assert same(a, b)
    c = take(pipeline.build_train_iterator(tiny_config(seed=1)), 3)
    assert not np.array_equal(a[0]["left"], c[0]["left"])


def test_mixture_follows_weights():
    near = "synthetic:300@seed=0,h=30,w=48,max_disp=8"
    far = "synthetic:300@seed=1,h=30,w=48,min_disp=30,max_disp=40"
    c = tiny_config(train=((near, 3.0), (far, 1.0)))
    c.data.augment.enabled = False  # keep disparities recognisable
    batches = take(pipeline.build_train_iterator(c), 10)
    means = np.concatenate(
        [[d[v].mean() for d, v in zip(b["disparity"], b["valid"], strict=True)] for b in batches]
    )
    assert 0.1 < np.mean(means > 20) < 0.4  # a quarter of the samples come from the second source


def test_exact_restore_from_state():
    it = pipeline.build_train_iterator(tiny_config())
    take(it, 2)
    state = it.get_state()
    expected = take(it, 3)
    fresh = pipeline.build_train_iterator(tiny_config())
    fresh.set_state(state)
    assert same(take(fresh, 3), expected)


def test_orbax_round_trip(tmp_path):
    it = pipeline.build_train_iterator(tiny_config())
    take(it, 2)
    with ocp.CheckpointManager(tmp_path / "ckpt") as mngr:
        mngr.save(7, args=ocp.args.Composite(data=pipeline.save_args(it)))
        mngr.wait_until_finished()
    expected = take(it, 2)
    fresh = pipeline.build_train_iterator(tiny_config())
    with ocp.CheckpointManager(tmp_path / "ckpt") as mngr:
        mngr.restore(7, args=ocp.args.Composite(data=pipeline.restore_args(fresh)))
    assert same(take(fresh, 2), expected)


def test_refuses_state_from_a_different_pipeline():
    it = pipeline.build_train_iterator(tiny_config())
    next(it)
    state = it.get_state()
    other = pipeline.build_train_iterator(tiny_config(workers=2))  # no worker starts before next()
    with pytest.raises(CheckpointError, match=r"workers=0.*data\.workers=0"):
        other.set_state(state)
    other.close()
    other = pipeline.build_train_iterator(tiny_config(seed=5))
    with pytest.raises(CheckpointError, match="seed"):
        other.set_state(state)
    with pytest.raises(CheckpointError, match="not from"):
        other.set_state({"next_index": 3})


def test_two_processes_see_disjoint_halves_of_the_global_batch():
    single = take(pipeline.build_train_iterator(tiny_config()), 2)
    halves = [take(pipeline.build_train_iterator(tiny_config(), p, 2), 2) for p in (0, 1)]
    for step in range(2):
        for p in (0, 1):
            local = halves[p][step]
            assert local["left"].shape[0] == 2
            # Process p holds global positions p, p + 2, ...: disjoint and complete.
            for k in local:
                assert np.array_equal(local[k], single[step][k][p::2])
    with pytest.raises(ConfigError, match="multiple"):
        pipeline.build_train_iterator(tiny_config(), 0, 3)


class Flaky:
    """A source whose every third sample is a corrupt file."""

    def __init__(self, n):
        self.inner = SyntheticStereo(length=n, seed=3, height=30, width=48)

    def __len__(self):
        return len(self.inner)

    def __getitem__(self, index):
        if index % 3 == 0:
            raise DataError(f"/data/flaky/{index}.png: cannot decode")
        return self.inner[index]


def test_skip_bad_counts_instead_of_failing(monkeypatch):
    monkeypatch.setitem(SOURCES, "flaky", lambda rest: Flaky(int(rest)))
    c = tiny_config(train=(("flaky:30", 1.0),), skip_bad=True)
    it = pipeline.build_train_iterator(c)
    take(it, 4)
    assert it.num_skipped > 0
    assert it.get_state()["nbs_data"]["num_skipped"] == it.num_skipped
    c = tiny_config(train=(("flaky:30", 1.0),), skip_bad=False)
    with pytest.raises(DataError, match="cannot decode"):
        take(pipeline.build_train_iterator(c), 4)


def test_bad_mixture_config():
    for bad in ((), (("synthetic:4", 0.0),), (("synthetic:4", "x"),), (("synthetic:4",),)):
        with pytest.raises(ConfigError):
            pipeline.build_train_iterator(tiny_config(train=bad))
    with pytest.raises(ConfigError):
        pipeline.parse_mixture(5)
    with pytest.raises(ConfigError, match="kind"):
        pipeline.build_train_iterator(tiny_config(train=(("nosuchkind:/x", 1.0),)))
    assert pipeline.parse_mixture({"a:1": 2, "b:2": 1}) == (("a:1", 2.0), ("b:2", 1.0))


def test_synthetic_without_size_renders_at_the_training_resolution():
    src = pipeline.open_train_source("synthetic:5@seed=1", (24, 40))
    assert (src.height, src.width, len(src)) == (24, 40, 5)
    assert pipeline.open_train_source("synthetic:5", (24, 40)).width == 40
    assert pipeline.open_train_source("synthetic:5@h=30", (24, 40)).height == 30


def test_eval_source_is_held_out_synthetic_by_default():
    c = tiny_config()
    src = pipeline.build_eval_source(c)
    assert len(src) == c.eval.samples and src[0]["left"].shape == (24, 40, 3)
    assert src.seed == c.eval.seed != c.data.seed
    c.eval.data = "synthetic:100@seed=4,h=20,w=30"
    c.eval.samples = 3
    src = pipeline.build_eval_source(c)
    assert len(src) == 3 and src[2]["left"].shape == (20, 30, 3)


def test_to_global_batch():
    mesh = jax.sharding.Mesh(
        np.array(jax.devices()[:8]).reshape(4, 2, 1), ("data", "fsdp", "tensor")
    )
    c = tiny_config()
    c.train.batch_size = 8
    local = next(pipeline.build_train_iterator(c))
    batch = pipeline.to_global_batch(local, mesh)
    assert batch["left"].shape == (8, 24, 40, 3)
    assert batch["left"].sharding.spec[0] == ("data", "fsdp")
    assert np.array_equal(np.asarray(batch["disparity"]), local["disparity"])


@pytest.mark.slow
def test_worker_processes_give_the_same_batches_and_restore():
    reference = take(pipeline.build_train_iterator(tiny_config()), 4)
    it = pipeline.build_train_iterator(tiny_config(workers=2))
    try:
        got = take(it, 2)
        state = it.get_state()
        assert same(got, reference[:2])
    finally:
        it.close()
    fresh = pipeline.build_train_iterator(tiny_config(workers=2))
    try:
        fresh.set_state(state)
        assert same(take(fresh, 2), reference[2:])
    finally:
        fresh.close()


def test_mixture_presets_name_known_kinds():
    from nbs_jax.data import mixtures, split_spec

    for name, preset in mixtures.PRESETS.items():
        mixture = pipeline.parse_mixture(preset("/data"))
        assert all(split_spec(spec)[0] in SOURCES for spec, _ in mixture), name
    stage2 = mixtures.stage2("/data")
    kinds = [split_spec(spec)[0] for spec, _ in stage2]
    assert len(stage2) == 16 and len(set(kinds)) == 16
    assert {"fsd", "synthetic", "eth3d", "middlebury"} <= set(kinds)
    assert sum(w for _, w in stage2) == pytest.approx(1.0)
    assert [split_spec(s)[0] for s, _ in mixtures.stage3()] == ["fsd", "eth3d", "middlebury"]
    standin = pipeline.open_train_source(mixtures.INTERNAL_STANDIN, (546, 966))
    assert (standin.height, standin.width) == (720, 1280)


def test_synthetic_training_renders_with_the_crop_margin():
    # Room for the crop at scale 1: without it every sample would be upscaled.
    src = pipeline.open_train_source("synthetic:5@seed=1", (24, 40), margin=8)
    assert (src.height, src.width) == (32, 48)
    assert pipeline.open_train_source("synthetic:5@h=30,w=50", (24, 40), margin=8).width == 50


def test_plain_crops_keep_the_native_scale():
    # Augmentation off: crops of the source, no resampling, so a constant
    # integer shift stays exact (the matching ladder's D0).
    config = tiny_config(
        train=(
            (
                "synthetic:50@seed=3,layout=plane,texture=dots,min_disp=8,max_disp=24,"
                "disp_step=8,photometric=0",
                1.0,
            ),
        ),  # fmt: skip
    )
    with config.unlocked():
        config.data.augment.enabled = False
    batch = next(pipeline.build_train_iterator(config))
    for d in batch["disparity"]:
        assert float(np.median(d)) in (8.0, 16.0, 24.0)
