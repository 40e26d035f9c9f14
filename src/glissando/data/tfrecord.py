"""TFRecord files and ``tf.train.Example`` messages without TensorFlow.

TFRecord framing, per record: ``uint64 length`` (little endian), ``uint32 masked_crc32c(length
bytes)``, ``length`` bytes of data, ``uint32 masked_crc32c(data)``; with
``masked(crc) = ((crc >> 15) | (crc << 17)) + 0xa282ead8 (mod 2^32)`` and CRC-32C the Castagnoli
CRC (reflected polynomial 0x82F63B78, initial value and final xor 0xFFFFFFFF).

The Example protobuf classes are built at run time from a descriptor defined here, with the field
numbers of tensorflow/core/example/{example,feature}.proto::

    Example  { Features features = 1; }
    Features { map<string, Feature> feature = 1; }
    Feature  { oneof kind { BytesList bytes_list = 1; FloatList float_list = 2;
                            Int64List int64_list = 3; } }
    BytesList { repeated bytes value = 1; }
    FloatList { repeated float value = 1 [packed = true]; }
    Int64List { repeated int64 value = 1 [packed = true]; }

They live in a private descriptor pool (package ``glissando.tfexample``), so they never clash
with a real TensorFlow installation, and their wire format is identical to TensorFlow's.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable, Iterator
from functools import lru_cache
from typing import Any

import numpy as np

_CRC32C_POLY = 0x82F63B78
_MASK_DELTA = 0xA282EAD8


class RecordError(ValueError):
    """A TFRecord file is truncated or fails its CRC check (the message names file and offset)."""


@lru_cache(maxsize=1)
def _crc_tables() -> tuple[list[int], ...]:
    """Slicing-by-8 tables for CRC-32C (table 0 is the classic byte table)."""
    table0 = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ _CRC32C_POLY if crc & 1 else crc >> 1
        table0.append(crc)
    tables = [table0]
    for _ in range(7):
        previous = tables[-1]
        tables.append([(previous[i] >> 8) ^ table0[previous[i] & 0xFF] for i in range(256)])
    return tuple(tables)


def crc32c_naive(data: bytes) -> int:
    """Bitwise CRC-32C, the obviously-correct reference for :func:`crc32c`."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ _CRC32C_POLY if crc & 1 else crc >> 1
    return crc ^ 0xFFFFFFFF


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli) of ``data`` as an unsigned 32-bit int (slicing-by-8 tables)."""
    t0, t1, t2, t3, t4, t5, t6, t7 = _crc_tables()
    crc = 0xFFFFFFFF
    view = memoryview(data).cast("B")
    n8 = len(view) // 8 * 8
    if n8:
        words = np.frombuffer(view[:n8], dtype="<u4").tolist()
        for i in range(0, len(words), 2):
            low = words[i] ^ crc
            high = words[i + 1]
            crc = (
                t7[low & 0xFF]
                ^ t6[(low >> 8) & 0xFF]
                ^ t5[(low >> 16) & 0xFF]
                ^ t4[low >> 24]
                ^ t3[high & 0xFF]
                ^ t2[(high >> 8) & 0xFF]
                ^ t1[(high >> 16) & 0xFF]
                ^ t0[high >> 24]
            )
    for byte in view[n8:]:
        crc = t0[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC: ``((crc >> 15) | (crc << 17)) + 0xa282ead8 mod 2^32``."""
    crc = crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


def write_tfrecord(path: str | os.PathLike, records: Iterable[bytes]) -> int:
    """Write ``records`` (serialized messages) as a TFRecord file; returns the number written."""
    count = 0
    with open(path, "wb") as handle:
        for data in records:
            data = bytes(data)
            length = struct.pack("<Q", len(data))
            handle.write(length)
            handle.write(struct.pack("<I", masked_crc32c(length)))
            handle.write(data)
            handle.write(struct.pack("<I", masked_crc32c(data)))
            count += 1
    return count


def iter_tfrecord(path: str | os.PathLike, verify: bool = True) -> Iterator[tuple[int, bytes]]:
    """Yield ``(byte offset, data)`` of each record of a TFRecord file.

    Raises :class:`RecordError` (naming the file and offset) on truncation or, with
    ``verify=True``, on a CRC mismatch of the length or the data.
    """
    with open(path, "rb") as handle:
        while True:
            offset = handle.tell()
            header = handle.read(12)
            if not header:
                return
            yield offset, _read_record(handle, header, path, offset, verify)


def read_record_at(path: str | os.PathLike, offset: int, verify: bool = True) -> bytes:
    """The data of the single record starting at byte ``offset``."""
    with open(path, "rb") as handle:
        handle.seek(offset)
        return _read_record(handle, handle.read(12), path, offset, verify)


def _read_record(handle, header: bytes, path, offset: int, verify: bool) -> bytes:
    """The data of the record at byte ``offset`` whose 12-byte ``header`` was just read from
    ``handle``; :class:`RecordError` on truncation or (``verify``) a CRC mismatch."""
    if len(header) < 12:
        raise RecordError(f"{path}: truncated record header at byte {offset}")
    (length,) = struct.unpack("<Q", header[:8])
    if verify and masked_crc32c(header[:8]) != struct.unpack("<I", header[8:])[0]:
        raise RecordError(f"{path}: length CRC mismatch at byte {offset}")
    data = handle.read(length)
    footer = handle.read(4)
    if len(data) < length or len(footer) < 4:
        raise RecordError(f"{path}: truncated record at byte {offset}")
    if verify and masked_crc32c(data) != struct.unpack("<I", footer)[0]:
        raise RecordError(f"{path}: data CRC mismatch in the record at byte {offset}")
    return data


@lru_cache(maxsize=1)
def example_classes() -> dict[str, type]:
    """The message classes ``Example, Features, Feature, BytesList, FloatList, Int64List``."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    FD = descriptor_pb2.FieldDescriptorProto
    file = descriptor_pb2.FileDescriptorProto(
        name="glissando/tfexample.proto", package="glissando.tfexample", syntax="proto3"
    )

    def message(name: str):
        msg = file.message_type.add()
        msg.name = name
        return msg

    def field(msg, name, number, ftype, label=FD.LABEL_OPTIONAL, type_name=None, packed=False):
        f = msg.field.add(name=name, number=number, type=ftype, label=label)
        if type_name:
            f.type_name = type_name
        if packed:
            f.options.packed = True
        return f

    pkg = ".glissando.tfexample."
    field(message("BytesList"), "value", 1, FD.TYPE_BYTES, FD.LABEL_REPEATED)
    field(message("FloatList"), "value", 1, FD.TYPE_FLOAT, FD.LABEL_REPEATED, packed=True)
    field(message("Int64List"), "value", 1, FD.TYPE_INT64, FD.LABEL_REPEATED, packed=True)
    feature = message("Feature")
    feature.oneof_decl.add(name="kind")
    for name, number, type_name in (
        ("bytes_list", 1, "BytesList"),
        ("float_list", 2, "FloatList"),
        ("int64_list", 3, "Int64List"),
    ):
        f = field(feature, name, number, FD.TYPE_MESSAGE, type_name=pkg + type_name)
        f.oneof_index = 0
    features = message("Features")
    entry = features.nested_type.add(name="FeatureEntry")
    entry.options.map_entry = True
    field(entry, "key", 1, FD.TYPE_STRING)
    field(entry, "value", 2, FD.TYPE_MESSAGE, type_name=pkg + "Feature")
    field(
        features,
        "feature",
        1,
        FD.TYPE_MESSAGE,
        FD.LABEL_REPEATED,
        type_name=pkg + "Features.FeatureEntry",
    )
    field(message("Example"), "features", 1, FD.TYPE_MESSAGE, type_name=pkg + "Features")

    pool = descriptor_pool.DescriptorPool()
    pool.Add(file)
    classes = {}
    for name in ("Example", "Features", "Feature", "BytesList", "FloatList", "Int64List"):
        classes[name] = message_factory.GetMessageClass(
            pool.FindMessageTypeByName(f"glissando.tfexample.{name}")
        )
    return classes


def make_example(features: dict[str, Any]) -> bytes:
    """Serialize a ``tf.train.Example`` from ``{name: value}``.

    ``bytes`` / ``str`` / lists of them become a BytesList; float arrays / lists of floats a
    FloatList; int arrays / lists of ints an Int64List.
    """
    example = example_classes()["Example"]()
    for name, value in features.items():
        feature = example.features.feature[name]
        if isinstance(value, (bytes, str)):
            value = [value]
        if isinstance(value, (list, tuple)) and value and isinstance(value[0], (bytes, str)):
            feature.bytes_list.value.extend(v.encode() if isinstance(v, str) else v for v in value)
            continue
        array = np.asarray(value)
        if array.dtype.kind in "iub":
            feature.int64_list.value.extend(array.reshape(-1).astype(np.int64).tolist())
        elif array.dtype.kind == "f":
            feature.float_list.value.extend(array.reshape(-1).astype(np.float32).tolist())
        else:
            raise TypeError(f"make_example: feature {name!r} has unsupported type {array.dtype}")
    return example.SerializeToString()


def parse_example(data: bytes) -> dict[str, Any]:
    """Parse a serialized Example: ``{name: list[bytes] | float32 array | int64 array}``."""
    example = example_classes()["Example"]()
    example.ParseFromString(data)
    out: dict[str, Any] = {}
    for name, feature in example.features.feature.items():
        kind = feature.WhichOneof("kind")
        if kind == "bytes_list":
            out[name] = list(feature.bytes_list.value)
        elif kind == "float_list":
            out[name] = np.asarray(feature.float_list.value, dtype=np.float32)
        elif kind == "int64_list":
            out[name] = np.asarray(feature.int64_list.value, dtype=np.int64)
        else:
            out[name] = []
    return out
