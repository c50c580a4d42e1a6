"""RLDS episodes (Open X-Embodiment, TFDS-built) read from TFRecord files without TensorFlow.

A TFDS RLDS shard is a TFRecord file: records framed as ``uint64 length``, ``uint32 masked_crc32c(length)``,
``data``, ``uint32 masked_crc32c(data)`` (little-endian), each ``data`` a serialized ``tf.train.Example``
holding one episode. Its features are flattened with ``/`` (``steps/observation/state``,
``episode_metadata/file_path``); the per-step values of a ``steps/...`` feature are concatenated, so the
step count is the value count divided by the per-step size given in ``features.json``.

The ``Example`` protobuf is decoded by a small wire-format reader (``Example.features = 1``;
``Features.feature = 1`` a map ``string -> Feature``; ``Feature`` one of ``bytes_list = 1``,
``float_list = 2``, ``int64_list = 3``, each ``repeated value = 1``, packed or not). crc32c comes from
``google_crc32c`` when installed, else a pure-Python table.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np

# --------------------------------------------------------------------------- crc32c

_CRC_TABLE: list[int] | None = None


def _crc32c_py(data: bytes) -> int:
    global _CRC_TABLE
    if _CRC_TABLE is None:
        table = []
        for i in range(256):
            c = i
            for _ in range(8):
                c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
            table.append(c)
        _CRC_TABLE = table
    table, crc = _CRC_TABLE, 0xFFFFFFFF
    for b in data:
        crc = table[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


try:
    import google_crc32c as _gcrc

    def crc32c(data: bytes) -> int:
        """CRC-32C (Castagnoli) of ``data``."""
        return _gcrc.value(bytes(data))

except ImportError:  # pragma: no cover - depends on the environment
    crc32c = _crc32c_py


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC: rotate right by 15 and add 0xa282ead8."""
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


# --------------------------------------------------------------------------- TFRecord framing


def iter_tfrecord(path: str | Path, check_crc: bool = True) -> Iterator[bytes]:
    """The records of a TFRecord file; a bad length or data CRC raises ``ValueError`` naming the offset."""
    path = Path(path)
    with open(path, "rb") as f:
        buf = f.read()
    pos, n = 0, len(buf)
    while pos < n:
        if n - pos < 12:
            raise ValueError(f"{path}: truncated record header at byte {pos}")
        header = buf[pos : pos + 8]
        (length,) = struct.unpack("<Q", header)
        (len_crc,) = struct.unpack("<I", buf[pos + 8 : pos + 12])
        if check_crc and masked_crc32c(header) != len_crc:
            raise ValueError(f"{path}: corrupted TFRecord, length CRC mismatch at byte {pos}")
        start, end = pos + 12, pos + 12 + length
        if end + 4 > n:
            raise ValueError(f"{path}: truncated record at byte {pos} (length {length}, file {n} bytes)")
        data = buf[start:end]
        (data_crc,) = struct.unpack("<I", buf[end : end + 4])
        if check_crc and masked_crc32c(data) != data_crc:
            raise ValueError(f"{path}: corrupted TFRecord, data CRC mismatch in the record at byte {pos}")
        yield data
        pos = end + 4


# --------------------------------------------------------------------------- protobuf wire format


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise ValueError("truncated varint in protobuf message")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise ValueError("varint too long in protobuf message")


def _fields(buf: bytes) -> Iterator[tuple[int, int, bytes | int]]:
    """``(field_number, wire_type, value)`` of a message: bytes for length-delimited/fixed, int for varint."""
    pos, n = 0, len(buf)
    while pos < n:
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos : pos + 8], pos + 8
        elif wire == 2:
            size, pos = _varint(buf, pos)
            value, pos = buf[pos : pos + size], pos + size
        elif wire == 5:
            value, pos = buf[pos : pos + 4], pos + 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        if pos > n:
            raise ValueError("truncated protobuf message")
        yield number, wire, value


def _message(value: bytes | int, what: str) -> bytes:
    """A field that must hold a nested message or bytes: a varint in its place means the record is corrupt."""
    if not isinstance(value, bytes):
        raise ValueError(
            f"corrupt tf.train.Example: {what} is a varint where a length-delimited field belongs"
        )
    return value


def _decode_feature(buf: bytes) -> list[bytes] | np.ndarray:
    for number, _, value in _fields(buf):
        if number in (1, 2, 3):
            value = _message(value, "a Feature's value list")
        if number == 1:  # BytesList
            return [_message(v, "a BytesList entry") for k, _, v in _fields(value) if k == 1]
        if number == 2:  # FloatList
            parts = []
            for k, _wire, v in _fields(value):
                if k == 1:  # packed (wire 2) or one fixed32 (wire 5)
                    parts.append(np.frombuffer(_message(v, "a FloatList entry"), dtype="<f4"))
            return np.concatenate(parts) if parts else np.zeros(0, np.float32)
        if number == 3:  # Int64List
            vals: list[int] = []
            for k, wire, v in _fields(value):
                if k != 1:
                    continue
                if wire == 0:
                    vals.append(v)
                else:
                    p = 0
                    while p < len(v):
                        x, p = _varint(v, p)
                        vals.append(x)
            return np.array(vals, dtype=np.uint64).astype(np.int64)  # two's complement
    return np.zeros(0, np.float32)  # empty Feature


def parse_example(data: bytes) -> dict[str, list[bytes] | np.ndarray]:
    """A serialized ``tf.train.Example`` as ``{name: list of bytes | float32 array | int64 array}``."""
    out: dict[str, list[bytes] | np.ndarray] = {}
    for number, _, features in _fields(data):
        if number != 1:
            continue
        for k, _, entry in _fields(_message(features, "Example.features")):
            if k != 1:
                continue
            name, value = None, b""
            for ek, _, ev in _fields(_message(entry, "a Features map entry")):
                if ek == 1:
                    name = _message(ev, "a feature name").decode("utf-8")
                elif ek == 2:
                    value = _message(ev, "a Feature")
            if name is None:
                raise ValueError("protobuf Features map entry without a key")
            out[name] = _decode_feature(value)
    return out


# --------------------------------------------------------------------------- features.json


def feature_specs(dataset_dir: str | Path) -> dict[str, dict]:
    """Flattened TFDS feature specs from ``features.json``: ``{name: {kind, shape, dtype, per_step}}``.

    ``kind`` is ``tensor``, ``image`` or ``text``; ``per_step`` is true under ``steps/``.
    """
    spec = json.loads((Path(dataset_dir) / "features.json").read_text())
    out: dict[str, dict] = {}

    def walk(node: dict, prefix: str, per_step: bool) -> None:
        if "featuresDict" in node:
            for key, child in node["featuresDict"]["features"].items():
                walk(child, f"{prefix}{key}/", per_step)
        elif "sequence" in node:
            walk(node["sequence"]["feature"], prefix, True)
        else:
            name = prefix.rstrip("/")
            if "text" in node:
                out[name] = {"kind": "text", "shape": (), "dtype": "string", "per_step": per_step}
            elif "image" in node:
                img = node["image"]
                shape = tuple(int(d) for d in img.get("shape", {}).get("dimensions", []))
                out[name] = {
                    "kind": "image",
                    "shape": shape,
                    "dtype": img.get("dtype", "uint8"),
                    "per_step": per_step,
                    "encoding": img.get("encodingFormat", ""),
                }
            elif "tensor" in node:
                t = node["tensor"]
                shape = tuple(int(d) for d in t.get("shape", {}).get("dimensions", []))
                out[name] = {"kind": "tensor", "shape": shape, "dtype": t["dtype"], "per_step": per_step}
            else:
                out[name] = {"kind": "unknown", "shape": (), "dtype": "", "per_step": per_step}

    walk(spec, "", False)
    return out


def _convert(name: str, raw: list[bytes] | np.ndarray, spec: dict | None, decode_images: bool):
    if spec is None:
        return raw
    if spec["kind"] == "text":
        strings = [b.decode("utf-8") for b in raw]
        return strings if spec["per_step"] else (strings[0] if strings else "")
    if spec["kind"] == "image":
        if not decode_images:
            return list(raw)
        import io

        from PIL import Image

        return (
            np.stack([np.asarray(Image.open(io.BytesIO(b))) for b in raw])
            if raw
            else np.zeros((0, *spec["shape"]), np.uint8)
        )
    arr = np.asarray(raw)
    dtype = np.dtype(spec["dtype"]) if spec["dtype"] != "string" else None
    if dtype is not None:
        arr = arr.astype(dtype)
    size = int(np.prod(spec["shape"])) if spec["shape"] else 1
    if spec["per_step"]:
        if size and arr.size % size:
            raise ValueError(f"feature {name}: {arr.size} values do not divide into steps of {spec['shape']}")
        return arr.reshape(-1, *spec["shape"])
    return arr.reshape(spec["shape"]) if spec["shape"] else (arr[0] if arr.size else arr)


# --------------------------------------------------------------------------- episodes


def tfrecord_files(dataset_dir: str | Path, split: str = "train") -> list[Path]:
    """The shards of ``split`` in a TFDS dataset folder (``<name>-<split>.tfrecord-XXXXX-of-YYYYY``)."""
    files = sorted(Path(dataset_dir).glob(f"*-{split}.tfrecord*"))
    if not files:
        raise FileNotFoundError(f"no {split} TFRecord shards in {dataset_dir}")
    return files


def iter_rlds_episodes(
    dataset_dir: str | Path,
    split: str = "train",
    features: list[str] | None = None,
    decode_images: bool = False,
    check_crc: bool = True,
) -> Iterator[dict]:
    """Episodes of an RLDS dataset as ``{flattened name: numpy array | str | list}``.

    Per-step tensors are ``(T, *shape)`` (e.g. ``steps/observation/state`` ``(T, 7)``), per-step text a list
    of ``T`` strings, per-episode scalars numpy scalars or ``str``. Images stay encoded bytes unless
    ``decode_images`` (needs Pillow). ``features`` restricts the output to those names.
    """
    specs = feature_specs(dataset_dir)
    wanted = set(features) if features is not None else None
    if wanted is not None:
        unknown = sorted(wanted - set(specs))
        if unknown:
            raise ValueError(f"unknown RLDS features {unknown}; features.json lists {sorted(specs)}")
    for path in tfrecord_files(dataset_dir, split):
        for record in iter_tfrecord(path, check_crc=check_crc):
            example = parse_example(record)
            yield {
                name: _convert(name, raw, specs.get(name), decode_images)
                for name, raw in example.items()
                if wanted is None or name in wanted
            }


def read_rlds_episodes(dataset_dir: str | Path, split: str = "train", **kwargs) -> list[dict]:
    """All episodes of ``split`` (see :func:`iter_rlds_episodes`)."""
    return list(iter_rlds_episodes(dataset_dir, split, **kwargs))


def rlds_tracks(
    dataset_dir: str | Path, feature: str = "steps/observation/state", split: str = "train"
) -> list[np.ndarray]:
    """One ``(C, T_i)`` float32 track per episode of a per-step tensor feature (for :func:`make_windows`)."""
    return [
        np.ascontiguousarray(ep[feature].reshape(len(ep[feature]), -1).T.astype(np.float32))
        for ep in iter_rlds_episodes(dataset_dir, split, features=[feature])
    ]
