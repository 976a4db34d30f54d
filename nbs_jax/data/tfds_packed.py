"""The packed set as a TFDS dataset, readable with `tfds.data_source` (no TensorFlow).

TFDS reads ArrayRecord datasets without TensorFlow as long as no feature needs
TF to decode: images stay encoded bytes (decoded by TFDS with OpenCV), arrays
are `tfds.features.Tensor` with zlib encoding. Writing works without TF too,
through a `GeneratorBasedBuilder` fed from a packed set, so images are copied
as bytes and never re-encoded:

    nbs data pack --data kitti2015:/data/kitti --out /data/packed/kitti --tfds
    ds = tfds.data_source("nbs_stereo", split="train", data_dir="/data/packed/kitti/tfds")
    ds[0]["left"], ds[0]["disparity"], json.loads(ds[0]["meta"])

Reading does not need this module: TFDS rebuilds the features from the
`features.json` it wrote. Examples keep the packed order (shuffling is
disabled), so index i here is index i of the `PackedSource`.
Features: `left`, `right` (H, W, 3) uint8; `disparity` (H, W) float32; `valid`,
`nocc` (H, W) bool (`has_nocc` says whether nocc is real); `calib` (6,) float32
in `CALIB_KEYS` order (`has_calib`); `meta` a JSON string with the sample's
meta and its exact float64 calib.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from nbs_jax.data.packed import PackedSource, decode_record
from nbs_jax.data.registry import parse_options
from nbs_jax.data.sample import CALIB_KEYS, Sample
from nbs_jax.errors import ConfigError, DataError

try:
    import tensorflow_datasets as tfds
except ImportError as e:  # an optional extra
    raise ConfigError(
        "the TFDS form of packed sets needs tensorflow-datasets: pip install 'nbs_jax[tfds]'"
    ) from e

NAME = "nbs_stereo"
SPLIT = "train"


def features() -> tfds.features.FeaturesDict:
    zlib = tfds.features.Encoding.ZLIB
    mask = lambda: tfds.features.Tensor(shape=(None, None), dtype=np.bool_, encoding=zlib)
    return tfds.features.FeaturesDict(
        {
            "left": tfds.features.Image(shape=(None, None, 3), dtype=np.uint8),
            "right": tfds.features.Image(shape=(None, None, 3), dtype=np.uint8),
            "disparity": tfds.features.Tensor(shape=(None, None), dtype=np.float32, encoding=zlib),
            "valid": mask(),
            "nocc": mask(),
            "has_nocc": tfds.features.Scalar(dtype=np.bool_),
            "calib": tfds.features.Tensor(shape=(len(CALIB_KEYS),), dtype=np.float32),
            "has_calib": tfds.features.Scalar(dtype=np.bool_),
            "meta": tfds.features.Text(),
        }
    )


class NbsStereo(tfds.core.GeneratorBasedBuilder):
    """Stereo pairs with disparity ground truth, from an `nbs data pack` set."""

    VERSION = tfds.core.Version("1.0.0")
    RELEASE_NOTES = {"1.0.0": "First release: the nbs sample format."}

    def __init__(self, *, packed_dir: str | Path | None = None, **kwargs: Any):
        # Optional so that TFDS can instantiate the class to read a prepared set.
        self._packed_dir = packed_dir
        super().__init__(**kwargs)

    def _info(self) -> tfds.core.DatasetInfo:
        return tfds.core.DatasetInfo(
            builder=self,
            description=__doc__.splitlines()[0],
            features=features(),
            disable_shuffling=True,
        )

    def _split_generators(self, dl_manager):
        del dl_manager
        if self._packed_dir is None:
            raise DataError("NbsStereo needs packed_dir=<a packed set> to be prepared")
        return {SPLIT: self._generate_examples(PackedSource(self._packed_dir))}

    def _generate_examples(self, packed: PackedSource):
        for i in range(len(packed)):
            sample = decode_record(packed.record(i), f"{packed.path}[{i}]", decode_images=False)
            calib = sample.get("calib")
            yield (
                i,
                {
                    "left": sample["left"],
                    "right": sample["right"],
                    "disparity": sample["disparity"],
                    "valid": sample["valid"],
                    "nocc": sample.get("nocc", np.zeros_like(sample["valid"])),
                    "has_nocc": "nocc" in sample,
                    "calib": np.array(
                        [calib[k] for k in CALIB_KEYS] if calib else [0.0] * len(CALIB_KEYS),
                        np.float32,
                    ),
                    "has_calib": calib is not None,
                    "meta": json.dumps({"meta": sample["meta"], "calib": calib}),
                },
            )


def write_tfds(packed_dir: str | Path, data_dir: str | Path) -> Path:
    """Writes the packed set at `packed_dir` as TFDS dataset `nbs_stereo` under
    `data_dir`; returns the dataset's version folder."""
    builder = NbsStereo(packed_dir=packed_dir, data_dir=str(data_dir), file_format="array_record")
    if builder.is_prepared():
        raise DataError(f"{builder.data_dir} already holds a prepared {NAME} dataset")
    builder.download_and_prepare()
    return Path(builder.data_dir)


def example_to_sample(example: dict[str, Any]) -> Sample:
    """A `tfds.data_source` example -> the nbs sample dict."""
    info = json.loads(example["meta"])
    sample: dict[str, Any] = {
        "left": example["left"],
        "right": example["right"],
        "disparity": np.asarray(example["disparity"], np.float32),
        "valid": np.asarray(example["valid"], bool),
        "meta": info["meta"],
    }
    if example["has_nocc"]:
        sample["nocc"] = np.asarray(example["nocc"], bool)
    if info.get("calib") is not None:
        sample["calib"] = info["calib"]
    return sample  # type: ignore[return-value]


class TfdsPackedSource:
    """A prepared `nbs_stereo` TFDS dataset as a random-access nbs source."""

    def __init__(self, data_dir: str | Path, split: str = SPLIT):
        self.data_dir = Path(data_dir).expanduser()
        try:
            self._source = tfds.data_source(
                NAME, split=split, data_dir=str(self.data_dir), download=False
            )
        except Exception as e:  # TFDS raises assorted errors for a missing/partial dataset
            raise DataError(f"cannot open TFDS dataset {NAME} under {self.data_dir}: {e}") from e

    @classmethod
    def from_spec(cls, spec: str) -> TfdsPackedSource:
        path, options = parse_options(spec)
        return cls(path, **options)

    def __len__(self) -> int:
        return len(self._source)

    def __getitem__(self, index: int) -> Sample:
        return example_to_sample(self._source[index])
