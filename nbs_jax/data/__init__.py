"""Stereo data: one sample format, readers for the paper's datasets, packed shards.

    from nbs_jax.data import open_source
    source = open_source("kitti2015:/data/kitti2015")   # len(source), source[i]

See `sample.py` for the sample dict, `registry.py` for the spec strings
(`KIND:PATH[@key=value,...]`), `readers/` for each dataset's decode rules,
`packed.py` / `tfds_packed.py` for ArrayRecord shards, and `skip.py` for
skipping corrupt files.
"""

from nbs_jax.data.registry import SOURCES, open_source, parse_options, register_source, split_spec
from nbs_jax.data.sample import CALIB_KEYS, Sample, Source, check_sample, make_calib, make_sample
from nbs_jax.data.skip import SkipBad

__all__ = [
    "CALIB_KEYS",
    "SOURCES",
    "Sample",
    "SkipBad",
    "Source",
    "check_sample",
    "make_calib",
    "make_sample",
    "open_source",
    "parse_options",
    "register_source",
    "split_spec",
]
