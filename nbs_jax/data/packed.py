"""Packed shards: any source written to ArrayRecord files, read back at random.

Reading millions of small files (and decoding PFM/EXR/HDF5) is slow on network
filesystems; `nbs data pack` writes a source once into a few large ArrayRecord
shards that grain reads with random access:

    <out>/nbs_packed.json                 index: shards, counts, codecs, skipped
    <out>/data-00000-of-00004.array_record

One record is one sample: `MAGIC | u32 header length | JSON header | payload`.
The header names each array's codec and byte range in the payload, plus the
sample's `meta` and `calib` (exact, as JSON). Images are PNG or JPEG bytes (the
source file's own bytes when they decode to exactly the reader's output, so
JPEG datasets are not re-encoded); the disparity is little-endian float32,
zlib-compressed or stored raw (lossless, inf/NaN included); masks are bit-packed and
zlib-compressed. No pickle: a packed set is safe to read from anywhere.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from nbs_jax.data import io
from nbs_jax.data.registry import parse_options
from nbs_jax.data.sample import Sample, Source, check_sample
from nbs_jax.errors import DataError

log = logging.getLogger(__name__)

MAGIC = b"NBSPACK1"
INDEX_FILE = "nbs_packed.json"
FORMAT_VERSION = 1
_U32 = struct.Struct("<I")
_PNG_MAGIC, _JPEG_MAGIC = b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff"


# --------------------------------------------------------------------------- one record


def _source_image_bytes(path: str | None, image: np.ndarray) -> tuple[bytes, str] | None:
    """The file's own bytes if it is an 8-bit 3-channel PNG/JPEG that decodes to `image`."""
    if not path:
        return None
    try:
        data = Path(path).read_bytes()
    except OSError:
        return None
    fmt = "png" if data.startswith(_PNG_MAGIC) else "jpeg" if data.startswith(_JPEG_MAGIC) else None
    if fmt is None:
        return None
    raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint8 or raw.ndim != 3 or raw.shape[2] != 3:
        return None  # gray/alpha/16-bit files are stored re-encoded, as the reader decoded them
    if not np.array_equal(io.to_rgb8(raw), image):
        return None
    return data, fmt


def _encode_image_field(
    image: np.ndarray, path: str | None, image_format: str, jpeg_quality: int
) -> tuple[bytes, str]:
    if image_format == "auto":
        found = _source_image_bytes(path, image)
        if found is not None:
            return found
        image_format = "png"
    return io.encode_image(image, image_format, jpeg_quality), image_format


def encode_record(
    sample: Sample,
    image_format: str = "auto",
    jpeg_quality: int = 95,
    zlib_level: int = 1,
    disparity_codec: str = "zlib",
) -> bytes:
    """Serialises one sample (see the module doc for the layout).

    `disparity_codec` "zlib" suits sparse ground truth (KITTI-like sets shrink
    several times); "raw" skips the ~10 ms decompression per 1K sample for
    dense float disparities, which zlib barely shrinks.
    """
    check_sample(sample)
    paths = sample["meta"].get("paths", {})
    arrays: dict[str, dict[str, Any]] = {}
    chunks: list[bytes] = []
    offset = 0

    def add(name: str, data: bytes, **info: Any) -> None:
        nonlocal offset
        arrays[name] = {**info, "offset": offset, "length": len(data)}
        chunks.append(data)
        offset += len(data)

    for view in ("left", "right"):
        data, fmt = _encode_image_field(sample[view], paths.get(view), image_format, jpeg_quality)
        add(view, data, codec=fmt)
    hw = list(sample["disparity"].shape)
    disparity = np.ascontiguousarray(sample["disparity"], dtype="<f4")
    if disparity_codec == "zlib":
        add("disparity", zlib.compress(disparity.tobytes(), zlib_level), codec="zlib-f4", shape=hw)
    elif disparity_codec == "raw":
        add("disparity", disparity.tobytes(), codec="raw-f4", shape=hw)
    else:
        raise DataError(f"disparity codec must be zlib or raw, got {disparity_codec!r}")
    for mask in ("valid", "nocc"):
        if mask in sample:
            bits = np.packbits(np.ascontiguousarray(sample[mask], dtype=bool).reshape(-1))
            add(mask, zlib.compress(bits.tobytes(), zlib_level), codec="zlib-bits", shape=hw)
    header: dict[str, Any] = {"arrays": arrays, "meta": sample["meta"]}
    if "calib" in sample:
        header["calib"] = sample["calib"]
    head = json.dumps(header, separators=(",", ":")).encode()
    return b"".join([MAGIC, _U32.pack(len(head)), head, *chunks])


def split_record(record: bytes, name: str = "<record>") -> tuple[dict[str, Any], memoryview]:
    """-> (header, payload) without decoding any array."""
    if not record.startswith(MAGIC):
        raise DataError(f"{name}: not an nbs packed record (bad magic)")
    start = len(MAGIC) + _U32.size
    (head_len,) = _U32.unpack_from(record, len(MAGIC))
    try:
        header = json.loads(record[start : start + head_len])
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{name}: corrupt record header: {e}") from e
    return header, memoryview(record)[start + head_len :]


def _array_bytes(header: dict, payload: memoryview, key: str) -> bytes:
    info = header["arrays"][key]
    return bytes(payload[info["offset"] : info["offset"] + info["length"]])


def decode_record(record: bytes, name: str = "<record>", decode_images: bool = True) -> Sample:
    """Inverse of `encode_record`. With `decode_images=False` the views stay
    encoded bytes (to copy them elsewhere without a decode/encode round trip)."""
    header, payload = split_record(record, name)
    try:
        sample: dict[str, Any] = {}
        for view in ("left", "right"):
            data = _array_bytes(header, payload, view)
            sample[view] = io.decode_image(data, f"{name}:{view}") if decode_images else data
        hw = tuple(header["arrays"]["disparity"]["shape"])
        raw = _array_bytes(header, payload, "disparity")
        if header["arrays"]["disparity"]["codec"] == "zlib-f4":
            raw = zlib.decompress(raw)
        sample["disparity"] = np.frombuffer(raw, "<f4").reshape(hw).astype(np.float32)
        for mask in ("valid", "nocc"):
            if mask in header["arrays"]:
                bits = np.frombuffer(zlib.decompress(_array_bytes(header, payload, mask)), np.uint8)
                sample[mask] = np.unpackbits(bits, count=hw[0] * hw[1]).reshape(hw).astype(bool)
    except (KeyError, ValueError, zlib.error) as e:
        raise DataError(f"{name}: corrupt packed record: {e!r}") from e
    if "calib" in header:
        sample["calib"] = header["calib"]
    sample["meta"] = header["meta"]
    return sample  # type: ignore[return-value]


# --------------------------------------------------------------------------- writing


def shard_name(k: int, n: int) -> str:
    return f"data-{k:05d}-of-{n:05d}.array_record"


def shard_bounds(num_samples: int, shards: int) -> list[int]:
    """Contiguous ranges: shard k packs indices [bounds[k], bounds[k+1])."""
    return [num_samples * k // shards for k in range(shards + 1)]


_worker_source: Source | None = None
_worker_options: dict[str, Any] = {}


def _init_worker(source: Source, options: dict[str, Any]) -> None:
    global _worker_source, _worker_options
    _worker_source, _worker_options = source, options


def _encode_index(index: int) -> tuple[int, bytes | None, str | None]:
    assert _worker_source is not None
    try:
        return index, encode_record(_worker_source[index], **_worker_options), None
    except DataError as e:
        return index, None, str(e)


def _encoded(source: Source, options: dict[str, Any], workers: int) -> Iterator[tuple]:
    indices = range(len(source))
    if workers <= 0:
        _init_worker(source, options)
        yield from map(_encode_index, indices)
        return
    # spawn, not fork: the parent may hold JAX/XLA threads that fork would break.
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(workers, initializer=_init_worker, initargs=(source, options)) as pool:
        yield from pool.imap(_encode_index, indices, chunksize=4)


def pack(
    source: Source,
    out_dir: str | Path,
    *,
    shards: int = 1,
    spec: str = "",
    image_format: str = "auto",
    jpeg_quality: int = 95,
    zlib_level: int = 1,
    disparity_codec: str = "zlib",
    skip_bad: bool = False,
    workers: int = 0,
    overwrite: bool = False,
    progress: bool = False,
) -> dict[str, Any]:
    """Writes `source` as ArrayRecord shards under `out_dir`; returns the index.

    A sample that raises `DataError` stops the pack, or with `skip_bad` is left
    out and listed under "skipped" in the index.
    """
    from array_record.python.array_record_module import ArrayRecordWriter

    if image_format not in ("auto", "png", "jpeg"):
        raise DataError(f"image format must be auto, png or jpeg, got {image_format!r}")
    out = Path(out_dir)
    if (out / INDEX_FILE).exists() and not overwrite:
        raise DataError(f"{out} already holds a packed set ({INDEX_FILE}); pass overwrite")
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob("data-*-of-*.array_record"):  # left by an overwritten pack
        stale.unlink()
    n = len(source)
    shards = max(1, min(int(shards), n))
    bounds = shard_bounds(n, shards)
    options = {
        "image_format": image_format,
        "jpeg_quality": jpeg_quality,
        "zlib_level": zlib_level,
        "disparity_codec": disparity_codec,
    }
    counts = [0] * shards
    skipped: list[dict[str, Any]] = []
    shard, writer = -1, None
    records = _encoded(source, options, workers)
    if progress:
        from tqdm import tqdm

        records = tqdm(records, total=n, desc=f"packing {spec or 'source'}", unit="sample")
    try:
        for index, record, error in records:
            while index >= bounds[shard + 1]:
                if writer is not None:
                    writer.close()
                shard += 1
                writer = ArrayRecordWriter(str(out / shard_name(shard, shards)), "group_size:1")
            if error is not None:
                if not skip_bad:
                    raise DataError(f"sample {index}: {error} (pass --skip-bad to leave it out)")
                log.warning("pack: skipping sample %d: %s", index, error)
                skipped.append({"index": index, "error": error})
                continue
            writer.write(record)
            counts[shard] += 1
    finally:
        if writer is not None:
            writer.close()
    if sum(counts) == 0:
        raise DataError(f"no sample of {spec or 'the source'} could be packed")
    index = {
        "format": "nbs-packed",
        "version": FORMAT_VERSION,
        "source": spec,
        "num_records": sum(counts),
        "shards": [{"file": shard_name(k, shards), "num_records": c} for k, c in enumerate(counts)],
        "image_format": image_format,
        "disparity_codec": disparity_codec,
        "skipped": skipped,
    }
    (out / INDEX_FILE).write_text(json.dumps(index, indent=2))
    return index


# --------------------------------------------------------------------------- reading


def read_index(path: str | Path) -> dict[str, Any]:
    index_file = Path(path) / INDEX_FILE
    try:
        index = json.loads(index_file.read_text())
    except FileNotFoundError as e:
        raise DataError(f"{path} is not a packed set: {INDEX_FILE} is missing") from e
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(f"cannot read {index_file}: {e}") from e
    if index.get("format") != "nbs-packed" or index.get("version", 0) > FORMAT_VERSION:
        raise DataError(f"{index_file}: not an nbs packed set of a known version")
    return index


class PackedSource:
    """Random-access source over packed shards (picklable: readers open lazily)."""

    def __init__(self, path: str | Path):
        from array_record.python.array_record_data_source import ArrayRecordDataSource

        self.path = Path(path).expanduser()
        self.index = read_index(self.path)
        files = [self.path / s["file"] for s in self.index["shards"] if s["num_records"]]
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise DataError(f"packed set {self.path} is missing shards: {', '.join(missing)}")
        self._records = ArrayRecordDataSource([str(f) for f in files])
        if len(self._records) != self.index["num_records"]:
            raise DataError(
                f"packed set {self.path}: shards hold {len(self._records)} records, "
                f"index says {self.index['num_records']}"
            )

    @classmethod
    def from_spec(cls, spec: str) -> PackedSource:
        path, options = parse_options(spec)
        if options:
            raise DataError(f"packed: takes no options, got {sorted(options)}")
        return cls(path)

    def __len__(self) -> int:
        return len(self._records)

    def record(self, index: int) -> bytes:
        return self._records[index]

    def __getitem__(self, index: int) -> Sample:
        if not -len(self) <= index < len(self):
            raise IndexError(f"packed: index {index} out of range [0, {len(self)})")
        index %= len(self)
        return decode_record(self._records[index], f"{self.path}[{index}]")

    def __repr__(self) -> str:
        return f"PackedSource({str(self.path)!r}, len={len(self)})"
