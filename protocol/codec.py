"""Binary encoding of protocol messages, with validation on every decode.

Layout of one encoded message::

    b"GCRL" | u8 wire version | u16 message kind | u16 schema version | u32 header length
    | header (UTF-8 JSON) | array bytes...

The JSON header holds the scalar fields under ``"f"`` and, under ``"a"``, one
descriptor per array: ``[dtype, shape, encoding, offset, nbytes]`` into the bytes after
the header. Arrays travel raw, or as PNG / JPEG for images (see protocol/README.md for
the measured trade-off). Anything malformed raises :class:`ProtocolError`, and nothing
else: the decoders are fuzzed to hold that promise.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import struct
import typing
from typing import Any, ClassVar, Literal, TypeVar, Union, get_args, get_origin

import numpy as np

from protocol.images import decode_image, encode_image, swap_rgb_bgr

MAGIC = b"GCRL"
WIRE_VERSION = 1
_PREFIX = struct.Struct("<4sBHHI")
MAX_MESSAGE_BYTES = 512 * 1024 * 1024
MAX_HEADER_BYTES = 4 * 1024 * 1024
MAX_ARRAY_DIMS = 6
ALLOWED_DTYPES = ("uint8", "int8", "int16", "int32", "int64", "float16", "float32", "float64", "bool")
ImageEncoding = Literal["raw", "png", "jpeg"]
# numpy works dtype.name out in Python (1.8 us a call, three times a message each way).
_DTYPES = {name: np.dtype(name) for name in ALLOWED_DTYPES}
_DTYPE_NAMES = {dtype: name for name, dtype in _DTYPES.items()}


def _dtype_name(dtype: np.dtype) -> str:
    return _DTYPE_NAMES.get(dtype) or dtype.name


class ProtocolError(ValueError):
    """A payload is not a valid message of the expected kind; the text says what is wrong."""


@dataclasses.dataclass(frozen=True)
class ArraySpec:
    """What an array field must look like; -1 in ``shape`` means any length."""

    dtype: str
    shape: tuple[int, ...]


def array_field(dtype: str, shape: tuple[int, ...], default: Any = dataclasses.MISSING) -> Any:
    meta = {"array": ArraySpec(dtype, shape)}
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default_factory=lambda: np.array(default, dtype=dtype), metadata=meta)


def arrays_field(dtype: str | None = None) -> Any:
    """A ``dict[str, np.ndarray]`` field (e.g. observations by key)."""
    return dataclasses.field(default_factory=dict, metadata={"arrays": dtype})


M = TypeVar("M", bound="Message")
_REGISTRY: dict[int, type[Message]] = {}


class Message:
    """Base of every wire message: subclasses are dataclasses with KIND and VERSION."""

    KIND: ClassVar[int]
    VERSION: ClassVar[int]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "KIND" in cls.__dict__:
            if cls.KIND in _REGISTRY:
                raise TypeError(f"message kind {cls.KIND} used twice")
            _REGISTRY[cls.KIND] = cls

    def encode(self, image_encoding: str = "raw") -> bytes:
        """Serialise; image arrays (uint8 HxW or HxWx3) use ``image_encoding``."""
        return encode(self, image_encoding)

    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
        message = decode(payload)
        if not isinstance(message, cls):
            raise ProtocolError(
                f"expected a {cls.__name__} message, got a {type(message).__name__}"
            )
        return message


def _is_image(value: np.ndarray) -> bool:
    return value.dtype == np.uint8 and (value.ndim == 2 or (value.ndim == 3 and value.shape[2] in (1, 3)))


def encode(message: Message, image_encoding: str = "raw") -> bytes:
    scalars: dict[str, Any] = {}
    arrays: dict[str, list[Any]] = {}
    blobs: list[bytes] = []
    offset = 0

    def add_array(name: str, value: np.ndarray) -> None:
        nonlocal offset
        value = np.ascontiguousarray(value)
        enc = image_encoding if image_encoding != "raw" and _is_image(value) and value.size else "raw"
        if enc == "jpeg" and not (value.ndim == 3 and value.shape[2] == 3):
            enc = "png"  # single-channel arrays are masks / label maps: keep them exact
        if enc == "raw":
            data = value.tobytes()
        else:  # arrays are RGB, cv2 writes BGR: flip so the PNG / JPEG itself is true RGB
            data = encode_image(swap_rgb_bgr(value), enc)
        arrays[name] = [_dtype_name(value.dtype), list(value.shape), enc, offset, len(data)]
        blobs.append(data)
        offset += len(data)

    for f in _layout(type(message)).fields:  # type: ignore[arg-type]
        value = getattr(message, f.name)
        if "array" in f.metadata:
            # The field's dtype, so a float64 box list from numpy still decodes.
            add_array(f.name, np.asarray(value, dtype=f.metadata["array"].dtype))
        elif "arrays" in f.metadata:
            for key, arr in value.items():
                add_array(f"{f.name}/{key}", np.asarray(arr))
        elif isinstance(value, (bytes, bytearray)):
            add_array(f.name, np.frombuffer(bytes(value), dtype=np.uint8))
        else:
            scalars[f.name] = _to_json(value)
    header = json.dumps({"f": scalars, "a": arrays}, separators=(",", ":")).encode()
    prefix = _PREFIX.pack(MAGIC, WIRE_VERSION, message.KIND, message.VERSION, len(header))
    return b"".join([prefix, header, *blobs])


def _to_json(value: Any) -> Any:
    if value is None or isinstance(value, (str, int, float)):  # most values: nothing to convert
        return value.item() if isinstance(value, np.generic) else value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_json(getattr(value, f.name)) for f in _layout(type(value)).fields}
    if isinstance(value, (list, tuple)):
        return [_to_json(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _to_json(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    return value


# Several encoded messages of one kind in one payload (an actor's mask requests for all its
# envs, and the service's answers to them): one Zenoh query instead of one per env.
#   b"GCRB" | u8 wire version | u32 count | u32 length x count | the encoded messages
BATCH_MAGIC = b"GCRB"
MAX_BATCH = 4096
_BATCH_PREFIX = struct.Struct("<4sBI")


def frame_batch(encoded: list[bytes]) -> bytes:
    """One payload holding already encoded messages, in order (see ``split_batch``)."""
    if not 0 < len(encoded) <= MAX_BATCH:
        raise ValueError(f"a batch holds 1 to {MAX_BATCH} messages, not {len(encoded)}")
    lengths = struct.pack(f"<{len(encoded)}I", *(len(e) for e in encoded))
    return b"".join([_BATCH_PREFIX.pack(BATCH_MAGIC, WIRE_VERSION, len(encoded)), lengths, *encoded])


def is_batch(payload: bytes | bytearray | memoryview) -> bool:
    return bytes(payload[:4]) == BATCH_MAGIC


def split_batch(payload: bytes | bytearray | memoryview) -> list[memoryview]:
    """The encoded messages of a ``frame_batch`` payload (decode each); ProtocolError if malformed."""
    view = memoryview(payload)
    if len(view) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"batch of {len(view)} bytes exceeds the {MAX_MESSAGE_BYTES}-byte limit")
    if len(view) < _BATCH_PREFIX.size:
        raise ProtocolError(f"batch of {len(view)} bytes is shorter than its {_BATCH_PREFIX.size}-byte prefix")
    magic, wire, count = _BATCH_PREFIX.unpack_from(view, 0)
    if magic != BATCH_MAGIC:
        raise ProtocolError(f"not a gcrl batch (magic {bytes(magic)!r}, expected {BATCH_MAGIC!r})")
    if wire != WIRE_VERSION:
        raise ProtocolError(f"batch wire version {wire} is not supported (this build speaks {WIRE_VERSION})")
    if not 0 < count <= MAX_BATCH or _BATCH_PREFIX.size + 4 * count > len(view):
        raise ProtocolError(f"batch claims {count} messages; a batch holds 1 to {MAX_BATCH} and its lengths")
    lengths = struct.unpack_from(f"<{count}I", view, _BATCH_PREFIX.size)
    start = _BATCH_PREFIX.size + 4 * count
    if start + sum(lengths) != len(view):
        raise ProtocolError(f"batch lengths add up to {sum(lengths)} bytes, the payload has {len(view) - start}")
    parts = []
    for length in lengths:
        parts.append(view[start:start + length])
        start += length
    return parts


def decode(payload: bytes | bytearray | memoryview) -> Message:
    """Decode any registered message; raise ProtocolError on anything malformed."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"payload must be bytes, got {type(payload).__name__}")
    try:
        view = memoryview(payload).cast("B") if isinstance(payload, memoryview) else memoryview(payload)
    except TypeError as exc:
        raise ProtocolError(f"payload is not a flat byte buffer: {exc}") from None
    if len(view) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"payload of {len(view)} bytes exceeds the {MAX_MESSAGE_BYTES}-byte limit")
    if len(view) < _PREFIX.size:
        raise ProtocolError(f"payload of {len(view)} bytes is shorter than the {_PREFIX.size}-byte prefix (truncated?)")
    magic, wire, kind, version, header_len = _PREFIX.unpack_from(view, 0)
    if magic != MAGIC:
        raise ProtocolError(f"not a gcrl message (magic {bytes(magic)!r}, expected {MAGIC!r})")
    if wire != WIRE_VERSION:
        raise ProtocolError(f"wire version {wire} is not supported (this build speaks {WIRE_VERSION})")
    cls = _REGISTRY.get(kind)
    if cls is None:
        raise ProtocolError(f"unknown message kind {kind}")
    if version != cls.VERSION:
        raise ProtocolError(
            f"{cls.__name__} schema version {version} is not supported (this build speaks {cls.VERSION}); "
            "run the same gcrl version on every host"
        )
    if header_len > MAX_HEADER_BYTES or _PREFIX.size + header_len > len(view):
        raise ProtocolError(f"header length {header_len} runs past the payload end (truncated?)")
    try:
        header = json.loads(bytes(view[_PREFIX.size : _PREFIX.size + header_len]).decode("utf-8"))
    except (ValueError, RecursionError) as exc:  # also too-long integers
        raise ProtocolError(f"{cls.__name__} header is not valid UTF-8 JSON: {exc}") from None
    if not isinstance(header, dict) or not isinstance(header.get("f"), dict) or not isinstance(header.get("a"), dict):
        raise ProtocolError(f"{cls.__name__} header must be an object with 'f' and 'a' tables")
    body = view[_PREFIX.size + header_len :]
    arrays = {name: _decode_array(cls, name, desc, body) for name, desc in header["a"].items()}
    end = 0
    for _, _, _, offset, nbytes in sorted(header["a"].values(), key=lambda d: (d[3], d[4])):
        if offset != end:
            raise ProtocolError(f"{cls.__name__}: arrays overlap or leave gaps at byte {offset} (expected {end})")
        end = offset + nbytes
    if end != len(body):
        raise ProtocolError(f"{cls.__name__} carries {len(body)} array bytes but its arrays use {end}")
    return _build_message(cls, header["f"], arrays)


def _decode_array(cls: type, name: Any, desc: Any, body: memoryview) -> np.ndarray:
    where = f"{cls.__name__}.{name}"
    if not isinstance(desc, list) or len(desc) != 5:
        raise ProtocolError(f"{where}: array descriptor must be [dtype, shape, encoding, offset, nbytes]")
    dtype, shape, enc, offset, nbytes = desc
    if dtype not in ALLOWED_DTYPES:
        raise ProtocolError(f"{where}: dtype {dtype!r} is not one of {', '.join(ALLOWED_DTYPES)}")
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_ARRAY_DIMS
        or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**31 for s in shape)
    ):
        raise ProtocolError(f"{where}: shape {shape!r} must be a list of at most {MAX_ARRAY_DIMS} non-negative ints")
    for label, number in (("offset", offset), ("nbytes", nbytes)):
        if not isinstance(number, int) or isinstance(number, bool) or number < 0:
            raise ProtocolError(f"{where}: {label} {number!r} must be a non-negative integer")
    if offset + nbytes > len(body):
        raise ProtocolError(f"{where}: bytes {offset}..{offset + nbytes} run past the payload end (truncated?)")
    data = body[offset : offset + nbytes]
    count = 1
    for s in shape:
        count *= s
    if enc == "raw":
        expected = count * _DTYPES[dtype].itemsize
        if expected != nbytes:
            raise ProtocolError(f"{where}: shape {shape} of {dtype} needs {expected} bytes, payload has {nbytes}")
        return np.frombuffer(data, dtype=_DTYPES[dtype]).reshape(shape).copy()
    if enc in ("png", "jpeg"):
        if dtype != "uint8" or len(shape) not in (2, 3) or count > 64 * 1024 * 1024:
            raise ProtocolError(f"{where}: {enc} is only for uint8 images, not {dtype} {shape}")
        try:
            image = decode_image(data, tuple(shape))
        except ValueError as exc:
            raise ProtocolError(f"{where}: {exc}") from None
        return swap_rgb_bgr(image)
    raise ProtocolError(f"{where}: unknown array encoding {enc!r}")


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    # Resolving string annotations costs ~0.5 ms; a message class's never change.
    return typing.get_type_hints(cls)


_SCALARS: dict[Any, tuple[type, ...]] = {int: (int,), float: (int, float), str: (str,), bool: (bool,)}


def _check(value: Any, tp: Any, where: str) -> Any:
    if tp is Any:
        return value
    if tp in _SCALARS:
        if isinstance(value, bool) and tp is not bool:
            raise ProtocolError(f"{where} must be {tp.__name__}, got a boolean")
        if not isinstance(value, _SCALARS[tp]):
            raise ProtocolError(f"{where} must be {tp.__name__}, got {type(value).__name__}")
        if tp is str:
            try:
                str(value).encode("utf-8")
            except UnicodeEncodeError:
                raise ProtocolError(f"{where} is not valid text (lone surrogate characters)") from None
        if tp is float:
            try:
                return float(value)  # type: ignore[arg-type]
            except OverflowError:
                raise ProtocolError(f"{where} = {value} is too large for a float") from None
        return value
    origin = get_origin(tp)
    if origin is Literal:
        if value not in get_args(tp):
            raise ProtocolError(f"{where} = {value!r} is not one of {get_args(tp)}")
        return value
    if origin in (Union, getattr(__import__("types"), "UnionType", Union)):
        if value is None and type(None) in get_args(tp):
            return None
        for option in get_args(tp):
            if option is type(None):
                continue
            try:
                return _check(value, option, where)
            except ProtocolError:
                continue
        raise ProtocolError(f"{where} = {value!r} has the wrong type")
    if origin in (list, tuple):
        if not isinstance(value, list):
            raise ProtocolError(f"{where} must be a list, got {type(value).__name__}")
        (item,) = get_args(tp)[:1]
        return [_check(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise ProtocolError(f"{where} must be an object, got {type(value).__name__}")
        _, val_tp = get_args(tp)
        return {k: _check(v, val_tp, f"{where}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ProtocolError(f"{where} must be an object, got {type(value).__name__}")
        layout = _layout(tp)  # type: ignore[arg-type]
        hints = layout.hints
        extra = set(value) - layout.names
        if extra:
            raise ProtocolError(f"{where} has unknown fields {sorted(extra)}")
        missing = [f.name for f in layout.fields if f.name not in value
                   and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
        if missing:
            raise ProtocolError(f"{where} is missing fields {missing}")
        return tp(**{k: _check(v, hints[k], f"{where}.{k}") for k, v in value.items()})  # type: ignore[operator]
    raise ProtocolError(f"{where}: unsupported field type {tp!r}")


@dataclasses.dataclass(frozen=True)
class _Layout:
    """What encoding and decoding need to know of a message class (or a dataclass nested in
    one), worked out once: ``dataclasses.fields`` costs about 5 us a call, and decoding asked
    for it five times a message."""

    fields: tuple[dataclasses.Field, ...]
    names: frozenset[str]
    hints: dict[str, Any]
    dict_fields: dict[str, dataclasses.Field]
    binary_fields: frozenset[str]


@functools.cache
def _layout(cls: type) -> _Layout:
    fields = dataclasses.fields(cls)
    hints = _hints(cls)
    return _Layout(
        fields=fields, names=frozenset(f.name for f in fields), hints=hints,
        dict_fields={f.name: f for f in fields if "arrays" in f.metadata},
        binary_fields=frozenset(f.name for f in fields if "array" in f.metadata or hints[f.name] is bytes),
    )


def _build_message(cls: type[M], scalars: dict[str, Any], arrays: dict[str, np.ndarray]) -> M:
    layout = _layout(cls)  # type: ignore[arg-type]
    hints, dict_fields, binary_fields = layout.hints, layout.dict_fields, layout.binary_fields
    kwargs: dict[str, Any] = {}
    misplaced = set(scalars) & (binary_fields | set(dict_fields))
    if misplaced:
        raise ProtocolError(f"{cls.__name__}: {sorted(misplaced)} must travel as arrays, not header values")
    for name, arr in arrays.items():
        base, _, key = str(name).partition("/")
        if base in dict_fields and key:
            dtype = dict_fields[base].metadata["arrays"]
            if dtype is not None and _dtype_name(arr.dtype) != dtype:
                raise ProtocolError(f"{cls.__name__}.{name}: dtype {arr.dtype.name} must be {dtype}")
            kwargs.setdefault(base, {})[key] = arr
        elif name in binary_fields and name not in scalars:
            kwargs[name] = arr
        else:
            raise ProtocolError(f"{cls.__name__}: {name!r} travels as an array but is not an array field")
    for f in layout.fields:
        where = f"{cls.__name__}.{f.name}"
        if "array" in f.metadata:
            spec: ArraySpec = f.metadata["array"]
            if f.name not in kwargs:
                raise ProtocolError(f"{where} is missing")
            arr = kwargs[f.name]
            if _dtype_name(arr.dtype) != spec.dtype:
                raise ProtocolError(f"{where}: dtype {arr.dtype.name} must be {spec.dtype}")
            if arr.ndim != len(spec.shape) or any(s != -1 and s != a for s, a in zip(spec.shape, arr.shape)):
                raise ProtocolError(f"{where}: shape {arr.shape} does not match {spec.shape}")
        elif "arrays" in f.metadata:
            kwargs.setdefault(f.name, {})
        elif hints[f.name] is bytes:
            if f.name not in kwargs:
                raise ProtocolError(f"{where} is missing")
            if kwargs[f.name].dtype != np.uint8 or kwargs[f.name].ndim != 1:
                raise ProtocolError(f"{where}: bytes must travel as a 1-D uint8 array")
            kwargs[f.name] = kwargs[f.name].tobytes()
        elif f.name in scalars:
            kwargs[f.name] = _check(scalars[f.name], hints[f.name], where)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ProtocolError(f"{where} is missing")
    unknown = (set(kwargs) | set(scalars)) - layout.names
    if unknown:
        raise ProtocolError(f"{cls.__name__} has unknown fields {sorted(unknown)}")
    try:
        message = cls(**kwargs)
        validate = getattr(message, "validate", None)
        if validate is not None:
            validate()
    except ProtocolError:
        raise
    except Exception as exc:  # a validate() tripping over odd values must still be a ProtocolError
        raise ProtocolError(f"{cls.__name__} is inconsistent: {type(exc).__name__}: {exc}") from None
    return message
