"""Wire format of the openpi policy-server protocol, and observation validation.

Arrays travel as msgpack maps ``{b"__ndarray__": True, b"data": bytes, b"dtype": str, b"shape": tuple}``
and numpy scalars as ``{b"__npgeneric__": True, b"data": item, b"dtype": str}``, exactly as
``openpi_client.msgpack_numpy`` writes them (byte keys included, so packed frames are identical
byte for byte). Decoding is stricter than openpi's: object/void dtypes and buffers whose size does
not match ``shape`` are rejected, because frames come from the network.

``validate_observation`` checks a decoded request against the policy metadata (docs/DESIGN.md
observation format) and raises :class:`ObservationError` naming the key at fault.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import msgpack
import numpy as np

# dtype kinds that cannot be rebuilt from raw bytes safely (object pointers, structured, complex).
_REJECTED_KINDS = ("V", "O", "c")
# Top-level request keys besides the observation itself.
CONTROL_KEYS = ("reset",)
# openpi clients conventionally call the language instruction "prompt".
INSTRUCTION_ALIASES = ("prompt",)


class ProtocolError(ValueError):
    """A frame that is not a well-formed msgpack-numpy message."""


class ObservationError(ValueError):
    """A well-formed message whose content does not match the policy's observation spec."""


def pack_array(obj: Any) -> Any:
    """msgpack ``default`` hook: numpy arrays and scalars as tagged maps (openpi layout)."""
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REJECTED_KINDS:
        raise ValueError(f"Unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _field(obj: dict, name: str) -> Any:
    """A tagged-map field under its bytes key (openpi) or its str key (other encoders)."""
    key = name.encode()
    if key in obj:
        return obj[key]
    if name in obj:
        return obj[name]
    raise ProtocolError(f"array map is missing its {name!r} field (has {sorted(map(str, obj))})")


def _dtype(obj: dict) -> np.dtype:
    raw = _field(obj, "dtype")
    try:
        dtype = np.dtype(raw.decode() if isinstance(raw, bytes) else raw)
    except TypeError as e:
        raise ProtocolError(f"array map has an invalid dtype {raw!r}: {e}") from None
    if dtype.kind in _REJECTED_KINDS:
        raise ProtocolError(f"array map has unsupported dtype {dtype.str!r} (object/void/complex)")
    return dtype


def unpack_array(obj: dict) -> Any:
    """msgpack ``object_hook``: rebuild tagged maps as numpy arrays/scalars, leave other maps alone."""
    if b"__ndarray__" in obj or "__ndarray__" in obj:
        dtype, data, shape = _dtype(obj), _field(obj, "data"), _field(obj, "shape")
        if not isinstance(data, (bytes, bytearray)):
            raise ProtocolError(f"array map 'data' must be bytes, got {type(data).__name__}")
        if not isinstance(shape, (list, tuple)) or not all(isinstance(d, int) and d >= 0 for d in shape):
            raise ProtocolError(f"array map 'shape' must be a list of non-negative ints, got {shape!r}")
        expected = math.prod(shape) * dtype.itemsize
        if len(data) != expected:
            raise ProtocolError(
                f"array map holds {len(data)} bytes but shape {tuple(shape)} of {dtype.str} needs {expected}"
            )
        return np.ndarray(buffer=data, dtype=dtype, shape=tuple(shape))
    if b"__npgeneric__" in obj or "__npgeneric__" in obj:
        dtype, item = _dtype(obj), _field(obj, "data")
        try:
            return dtype.type(item)
        except (TypeError, ValueError, OverflowError) as e:
            raise ProtocolError(f"numpy scalar map: cannot make {dtype.str} from {item!r}: {e}") from None
    return obj


Packer = functools.partial(msgpack.Packer, default=pack_array)
packb = functools.partial(msgpack.packb, default=pack_array)


def unpackb(data: bytes) -> Any:
    """Decode one frame; any malformation becomes a :class:`ProtocolError` describing it."""
    try:
        return msgpack.unpackb(data, object_hook=unpack_array)
    except ProtocolError:
        raise
    except Exception as e:  # msgpack raises ExtraData, FormatError, StackError, ValueError, ...
        raise ProtocolError(f"malformed msgpack frame ({len(data)} bytes): {type(e).__name__}: {e}") from None


def image_shapes(metadata: dict) -> dict[str, tuple[int, int, int]]:
    """Expected (H, W, 3) per camera from metadata ``cameras`` and ``image_size``.

    ``image_size`` may be an int (square), an (H, W) pair, or a {camera: int | (H, W)} dict.
    """
    size = metadata["image_size"]

    def hw(s: Any, cam: str) -> tuple[int, int, int]:
        if isinstance(s, int):
            return (s, s, 3)
        if isinstance(s, (list, tuple)) and len(s) == 2:
            return (int(s[0]), int(s[1]), 3)
        raise ValueError(f"metadata image_size for camera {cam!r} must be int or (H, W), got {s!r}")

    cams = list(metadata["cameras"])
    if isinstance(size, dict):
        return {c: hw(size[c], c) for c in cams}
    return {c: hw(size, c) for c in cams}


def observation_spec(metadata: dict) -> dict:
    """A human-readable description of the expected request, sent to clients in the metadata frame."""
    spec: dict[str, Any] = {
        "images": {c: {"shape": list(s), "dtype": "uint8"} for c, s in image_shapes(metadata).items()},
        "state": {"shape": [metadata["state_dim"]] if "state_dim" in metadata else None, "dtype": "float32"},
        "instruction": "str" if metadata.get("instruction", "text") == "text" else "str (optional)",
    }
    return spec


def _check_image(cam: str, img: Any, shape: tuple[int, int, int]) -> np.ndarray:
    where = f"images[{cam!r}]"
    if not isinstance(img, np.ndarray):
        raise ObservationError(f"{where}: expected a uint8 ndarray of shape {shape}, got {type(img).__name__}")
    if img.dtype != np.uint8:
        raise ObservationError(f"{where}: expected dtype uint8, got {img.dtype}")
    if img.shape != shape:
        raise ObservationError(f"{where}: expected shape {shape} (H, W, 3), got {img.shape}")
    return np.array(img)  # writable, contiguous copy: frames from the wire are read-only views


def _check_state(state: Any, state_dim: int | None) -> np.ndarray:
    if not isinstance(state, np.ndarray):
        raise ObservationError(f"state: expected a float32 ndarray, got {type(state).__name__}")
    if state.dtype.kind != "f":
        raise ObservationError(f"state: expected a floating dtype (float32), got {state.dtype}")
    if state.ndim != 1:
        raise ObservationError(f"state: expected shape (D,), got {state.shape}")
    if state_dim is not None and state.shape[0] != state_dim:
        raise ObservationError(f"state: expected length {state_dim}, got {state.shape[0]}")
    with np.errstate(over="ignore", invalid="ignore"):
        out = state.astype(np.float32)  # always a fresh writable array
    bad = ~np.isfinite(out)  # after the cast: a float64 1e300 becomes inf in float32
    if bad.any():
        idx = np.flatnonzero(bad).tolist()
        raise ObservationError(f"state: non-finite values (NaN/inf) at indices {idx} as float32 "
                               f"(sent {state.dtype} {state[idx].tolist()})")
    return out


def state_outside(state: np.ndarray, low: Any, high: Any) -> list[str]:
    """One line per state entry outside [low, high] (the metadata's ``state_range``); empty when all are inside."""
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    if low.shape != state.shape:
        return []
    return [f"state[{i}]={float(state[i]):.6g} is outside the training range [{low[i]:.6g}, {high[i]:.6g}]"
            for i in np.flatnonzero((state < low) | (state > high))]


def validate_observation(obs: Any, metadata: dict) -> dict:
    """Check a decoded request against the policy metadata; return a clean obs dict.

    The result holds exactly ``images`` (the metadata cameras, writable uint8 (H, W, 3)),
    ``state`` (float32 (D,)), ``instruction`` (str, when given) and ``step`` (int, optional: the
    environment step, which the policy's history uses to place the frame). ``prompt`` is accepted as an
    alias of ``instruction``; the control key ``reset`` is ignored here. Anything else raises
    :class:`ObservationError` naming the key and what was wrong.
    """
    if not isinstance(obs, dict):
        raise ObservationError(f"observation must be a map, got {type(obs).__name__}")
    if any(not isinstance(k, str) for k in obs):
        raise ObservationError(f"observation keys must be str, got {[k for k in obs if not isinstance(k, str)]}")
    allowed = {"images", "state", "instruction", "step", *INSTRUCTION_ALIASES, *CONTROL_KEYS}
    unknown = sorted(set(obs) - allowed)
    if unknown:
        raise ObservationError(f"unknown observation key(s) {unknown}; expected {sorted(allowed)}")

    for key in ("images", "state"):
        if key not in obs:
            raise ObservationError(f"missing key {key!r}")
    images = obs["images"]
    if not isinstance(images, dict):
        raise ObservationError(f"images: expected a map camera -> uint8 (H, W, 3), got {type(images).__name__}")
    shapes = image_shapes(metadata)
    missing = [c for c in shapes if c not in images]
    if missing:
        raise ObservationError(f"images: missing camera(s) {missing}; expected {list(shapes)}")
    extra = sorted(str(c) for c in images if c not in shapes)
    if extra:
        raise ObservationError(f"images: unknown camera(s) {extra}; expected {list(shapes)}")
    clean: dict[str, Any] = {
        "images": {c: _check_image(c, images[c], s) for c, s in shapes.items()},
        "state": _check_state(obs["state"], metadata.get("state_dim")),
    }

    names = [k for k in ("instruction", *INSTRUCTION_ALIASES) if k in obs]
    if len(names) > 1:
        raise ObservationError(f"give the instruction once, got both {names}")
    if names:
        text = obs[names[0]]
        if not isinstance(text, str):
            raise ObservationError(f"{names[0]}: expected str, got {type(text).__name__} ({text!r:.60})")
        clean["instruction"] = text
    elif metadata.get("instruction", "text") == "text":
        raise ObservationError("missing key 'instruction' (str; 'prompt' is accepted as an alias)")

    if "step" in obs:  # environment step of this frame: places it in the policy's history window
        step = obs["step"]
        if isinstance(step, (bool, np.bool_)) or not isinstance(step, (int, np.integer)) or step < 0:
            raise ObservationError(f"step: expected a non-negative int (environment step), got {step!r}")
        clean["step"] = int(step)
    if "reset" in obs and not isinstance(obs["reset"], (bool, np.bool_)):
        raise ObservationError(f"reset: expected bool, got {type(obs['reset']).__name__}")
    return clean
