"""Image codecs for frame-like zarr arrays (segment frames, overlay targets), inside zarr's codec pipeline.

A frame store is `uint8 [N, T, H, W, 3]` with one frame per inner chunk. Stored losslessly a
480x672 segment of 81 frames is ~78 MB, a lossless copy of what was a lossy video to begin
with. `ImageCodec` is a zarr v3 array->bytes codec that stores each inner chunk (one frame)
as one JPEG or JPEG XL image (imagecodecs), so every reader stays a plain zarr reader: the
codec's name and settings are in the array's `zarr.json` and the codec is registered with zarr
when this module is imported (cache_schema/segments.py imports it, and so does every reader of
the stores).

Settings (`decode.codec`, `render.codec`, or the dataset's `storage` defaults):

    {name: lossless}                                  today's: raw bytes + zstd (bit exact)
    {name: jpeg, quality: 90, subsampling: "444"}     libjpeg-turbo; 4:4:4 keeps thin coloured
                                                      overlay lines (skeleton targets) sharp
    {name: jpegxl, quality: 90, effort: 3}            libjxl (smaller at equal PSNR, slower)

A lossy codec makes what is read back differ from what was written, so writers take their
checksums from the decoded bytes (`roundtrip`), which is what `verify` recomputes later.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import imagecodecs
import numpy as np
from zarr.abc.codec import ArrayBytesCodec
from zarr.core.buffer import Buffer, NDBuffer
from zarr.core.common import parse_named_configuration
from zarr.registry import register_codec

CODEC_ID = "vidihand.image"
LOSSLESS = "lossless"
FORMATS = ("jpeg", "jpegxl")
NAMES = (LOSSLESS, *FORMATS)
SUBSAMPLINGS = ("444", "420")
DEFAULT_QUALITY = 90
DEFAULT_EFFORT = 3  # libjxl effort 1..9: 3 encodes ~real time at 480p; higher buys ~5% bytes


class CodecError(ValueError):
    """A codec setting that cannot be used (names the setting and the allowed values)."""


def normalize(spec: Any, where: str = "codec") -> dict:
    """A codec setting (a name or a mapping) as the canonical dict that provenance hashes.

    Only the keys that matter for the named codec are kept, so `{name: lossless, quality: 90}`
    and `lossless` are the same store."""
    if spec is None:
        spec = LOSSLESS
    if isinstance(spec, str):
        spec = {"name": spec}
    if not isinstance(spec, dict):
        raise CodecError(f"{where}: expected a codec name or a mapping with `name`, got {spec!r}")
    name = str(spec.get("name", LOSSLESS))
    if name not in NAMES:
        raise CodecError(f"{where}.name={name!r} is not a known frame codec; use one of {list(NAMES)}")
    unknown = sorted(set(spec) - {"name", "quality", "subsampling", "effort"})
    if unknown:
        raise CodecError(f"{where}: unknown key(s) {unknown}; a codec takes name, quality, subsampling, effort")
    if name == LOSSLESS:
        return {"name": LOSSLESS}
    quality = int(spec.get("quality", DEFAULT_QUALITY))
    if not 1 <= quality <= 100:
        raise CodecError(f"{where}.quality={quality} must be in 1..100")
    out: dict[str, Any] = {"name": name, "quality": quality}
    if name == "jpeg":
        sub = str(spec.get("subsampling", "444"))
        if sub not in SUBSAMPLINGS:
            raise CodecError(f"{where}.subsampling={sub!r} must be one of {list(SUBSAMPLINGS)}")
        out["subsampling"] = sub
    else:
        effort = int(spec.get("effort", DEFAULT_EFFORT))
        if not 1 <= effort <= 9:
            raise CodecError(f"{where}.effort={effort} must be in 1..9")
        out["effort"] = effort
    return out


def resolve(stage_value: Any, dataset_cfg: dict | None, artifact: str, where: str) -> dict:
    """The codec of one artifact: the stage's own setting, else the dataset's `storage.{artifact}`
    default (conf/dataset/*.yaml), else lossless."""
    if stage_value is not None:
        return normalize(stage_value, where)
    default = ((dataset_cfg or {}).get("storage") or {}).get(artifact)
    return normalize(default, f"dataset.storage.{artifact}")


def is_lossless(spec: dict) -> bool:
    return spec["name"] == LOSSLESS


def array_codecs(spec: dict) -> dict:
    """Keyword arguments of `zarr.create_array` for a frame array stored with `spec`."""
    if is_lossless(spec):
        return {}  # zarr's defaults: bytes + zstd, as the stores were made before codecs existed
    return {
        "serializer": ImageCodec(**{k: v for k, v in spec.items() if k != "name"}, format=spec["name"]),
        "compressors": None,
    }


def roundtrip(frames: np.ndarray, spec: dict) -> np.ndarray:
    """What a reader will get back for `frames` [..., H, W, 3] stored with `spec` (bit exact:
    the same library decodes the same bytes the same way)."""
    if is_lossless(spec):
        return frames
    codec = ImageCodec(**{k: v for k, v in spec.items() if k != "name"}, format=spec["name"])
    flat = frames.reshape(-1, *frames.shape[-3:])
    return np.stack([codec.decode_image(codec.encode_image(f)) for f in flat]).reshape(frames.shape)


@dataclass(frozen=True)
class ImageCodec(ArrayBytesCodec):
    """One uint8 RGB frame per chunk (chunk shape `[1, ..., 1, H, W, 3]`) as one JPEG / JPEG XL image."""

    is_fixed_size = False

    format: str = "jpeg"
    quality: int = DEFAULT_QUALITY
    subsampling: str = "444"
    effort: int = DEFAULT_EFFORT

    @classmethod
    def from_dict(cls, data: dict) -> ImageCodec:
        _, configuration = parse_named_configuration(data, CODEC_ID, require_configuration=True)
        return cls(**configuration)

    def to_dict(self) -> dict:
        config: dict[str, Any] = {"format": self.format, "quality": self.quality}
        if self.format == "jpeg":
            config["subsampling"] = self.subsampling
        else:
            config["effort"] = self.effort
        return {"name": CODEC_ID, "configuration": config}

    def evolve_from_array_spec(self, array_spec) -> ImageCodec:
        return replace(self)

    def validate(self, *, shape, dtype, chunk_grid) -> None:
        chunks = tuple(getattr(chunk_grid, "chunk_shape", ()) or ())
        native = dtype.to_native_dtype() if hasattr(dtype, "to_native_dtype") else np.dtype(dtype)
        if np.dtype(native) != np.uint8 or (chunks and (chunks[-1] != 3 or any(c != 1 for c in chunks[:-3]))):
            raise CodecError(
                f"{CODEC_ID}: stores uint8 chunks of one RGB frame [1, ..., 1, H, W, 3]; "
                f"got dtype {native} chunks {chunks}"
            )

    # -- one image --------------------------------------------------------------------
    def encode_image(self, image: np.ndarray) -> bytes:
        image = np.ascontiguousarray(image)
        if self.format == "jpeg":
            return bytes(imagecodecs.jpeg8_encode(image, level=self.quality, subsampling=self.subsampling))
        if self.format == "jpegxl":
            return bytes(imagecodecs.jpegxl_encode(image, level=self.quality, effort=self.effort))
        raise CodecError(f"{CODEC_ID}: unknown format {self.format!r}; use one of {list(FORMATS)}")

    def decode_image(self, data: bytes) -> np.ndarray:
        if self.format == "jpeg":
            return imagecodecs.jpeg8_decode(data)
        return imagecodecs.jpegxl_decode(data)

    # -- zarr's codec interface ----------------------------------------------------------
    def _encode_sync(self, chunk_array: NDBuffer, chunk_spec) -> Buffer | None:
        array = np.asarray(chunk_array.as_numpy_array())
        image = array.reshape(array.shape[-3:])
        return chunk_spec.prototype.buffer.from_bytes(self.encode_image(image))

    def _decode_sync(self, chunk_bytes: Buffer, chunk_spec) -> NDBuffer:
        image = self.decode_image(chunk_bytes.to_bytes())
        return chunk_spec.prototype.nd_buffer.from_numpy_array(image.reshape(chunk_spec.shape))

    async def _encode_single(self, chunk_array: NDBuffer, chunk_spec) -> Buffer | None:
        return self._encode_sync(chunk_array, chunk_spec)

    async def _decode_single(self, chunk_bytes: Buffer, chunk_spec) -> NDBuffer:
        return self._decode_sync(chunk_bytes, chunk_spec)

    def compute_encoded_size(self, input_byte_length: int, chunk_spec) -> int:
        raise NotImplementedError  # variable size: zarr does not ask for it


register_codec(CODEC_ID, ImageCodec)
