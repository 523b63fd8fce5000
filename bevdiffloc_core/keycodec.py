"""Feature-database keys stored in fewer than 8 bits a component (``compact_checkpoint --key-bits``).

A unit key's components are divided by their dimension's scale (the standard deviation over the
database, so the principal axes of a projected database, which differ tenfold in spread, each use all
the levels), then each row is rounded onto ``2**(bits-1) - 1`` levels either side of 0 of its own
largest component, and the levels are packed: 8 components in ``bits`` bytes. The reader multiplies
back by the dimension's scale and normalises each row, so a row's own scale need not be stored.

On the town's validation drives (docs/results/bench/compact.md) 5 bits a component over more axes kept
more of the lookup than 8 bits over fewer: a database of 1.15 m x 10° cells with 224 axes at 5 bits
(140 bytes an entry) looked up 64.7 % against 63.5 % for 1 m x 10° with 128 axes at 8 bits (128 bytes).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["KEY_BITS", "check_bits", "pack_keys", "pack_levels", "read_keys", "stored_keys", "unpack_keys",
           "unpack_levels"]

#: the widths a key's component may be stored in (8 is the plain int8 form of ``FeatureDatabase.state``)
KEY_BITS = (4, 5, 6, 7, 8)


def check_bits(bits: int) -> int:
    """``bits`` if keys can be stored in it, else ValueError naming the widths that can."""
    if bits not in KEY_BITS:
        raise ValueError(f"keys can be stored in {', '.join(map(str, KEY_BITS))} bits a component, "
                         f"not {bits}")
    return int(bits)


def _levels(bits: int) -> int:
    return 2 ** (check_bits(bits) - 1) - 1


def pack_keys(keys: torch.Tensor, bits: int, scale: torch.Tensor | None = None) -> dict:
    """Unit keys (N, D) -> {"packed": uint8 (N, ceil(D / 8) * bits), "bits", "dim", "scale" (D,)}
    (``scale``: each dimension's, default the keys' standard deviation)."""
    k = torch.as_tensor(keys).float()
    n, d = k.shape
    levels = _levels(bits)
    scale = (k.std(0) if scale is None else torch.as_tensor(scale).float()).clamp_min(1e-12)
    x = k / scale
    step = x.abs().amax(dim=1, keepdim=True).clamp_min(1e-12) / levels
    return pack_levels(torch.round(x / step).clamp_(-levels, levels), bits, scale)


def pack_levels(q: torch.Tensor, bits: int, scale: torch.Tensor) -> dict:
    """Levels (N, D) in [-L, L] (:func:`unpack_levels`'s) and each dimension's scale -> the packed form
    of :func:`pack_keys`, byte for byte the one they were unpacked from."""
    levels = _levels(bits)
    n, d = q.shape
    u = q.long() + levels  # 0 .. 2 * levels
    groups = -(-d // 8)
    u = F.pad(u, (0, groups * 8 - d)).reshape(n, groups, 8)
    word = (u << (bits * torch.arange(8))).sum(-1)  # at most 56 bits
    packed = ((word[..., None] >> (8 * torch.arange(bits))) & 255).to(torch.uint8)
    return {"packed": packed.reshape(n, groups * bits), "bits": int(bits), "dim": int(d),
            "scale": torch.as_tensor(scale).float().clone()}


def unpack_levels(stored: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """The levels of :func:`pack_keys`'s keys -> (int8 (N, D) in [-L, L], each dimension's scale (D,))."""
    bits, d = int(stored["bits"]), int(stored["dim"])
    levels = _levels(bits)
    packed = torch.as_tensor(stored["packed"])
    scale = torch.as_tensor(stored["scale"]).float()
    n = len(packed)
    groups = -(-d // 8)
    if packed.dtype != torch.uint8 or packed.shape != (n, groups * bits) or scale.shape != (d,):
        raise ValueError(f"packed keys of {bits} bits and {d} dimensions need uint8 (N, {groups * bits}) "
                         f"and a scale ({d},), got {packed.dtype} {tuple(packed.shape)} and "
                         f"{tuple(scale.shape)}")
    # 8 components a group of ``bits`` bytes, the first in the lowest bits: component j starts at bit
    # bits * j, so it lies in the 16 bits of bytes (bits * j) // 8 and the one after
    b = np.zeros((n, groups, bits + 1), np.uint16)
    b[..., :bits] = packed.numpy().reshape(n, groups, bits)
    out = np.empty((n, groups, 8), np.uint8)
    for j in range(8):
        k, o = divmod(bits * j, 8)
        out[..., j] = ((b[..., k] | (b[..., k + 1] << 8)) >> o) & (2 ** bits - 1)
    q = torch.from_numpy((out.reshape(n, groups * 8)[:, :d].astype(np.int16) - levels).astype(np.int8))
    return q, scale


def unpack_keys(stored: dict) -> torch.Tensor:
    """Inverse of :func:`pack_keys` -> unit keys (N, D) float32."""
    q, scale = unpack_levels(stored)
    return F.normalize(q.float() * scale, dim=1)


def stored_keys(keys: torch.Tensor | None, bits: int, q8: torch.Tensor | None = None,
                scale: torch.Tensor | None = None) -> dict:
    """A database's unit ``keys`` as checkpoint entries: ``{"keys": int8 (N, D)}`` (x 127) at 8 bits, else
    the packed form ``{"keys", "key_bits", "key_scale"}``. ``q8`` (and ``scale`` for packed keys): the
    form as read (:func:`read_keys`), written back byte for byte (``keys`` may then be None). (Int8 keys
    of a per-row scale were measured, docs/results/bench/compact.md: they gave a 128-axis database's
    fused pose nothing, so every model keeps the fixed x 127.)"""
    if bits != 8:
        p = pack_levels(q8, bits, scale) if q8 is not None else pack_keys(keys, bits)
        return {"keys": p["packed"], "key_bits": p["bits"], "key_scale": p["scale"]}
    if q8 is None:
        q8 = torch.round(keys * 127).clamp(-127, 127).to(torch.int8)
    return {"keys": q8}


def read_keys(d: dict) -> dict:
    """Inverse of :func:`stored_keys` -> {"keys": unit float32 (N, D), "q8": the int8 rows held in memory
    (packed keys: their levels, which pack back to the bytes read) or None, "norms" (N, 1), "bits",
    "scale" (each dimension's, packed keys only)}. ``keys`` is exactly ``q8 * scale / norms``."""
    q8, bits, scale = d["keys"], int(d.get("key_bits", 8)), None
    if bits != 8:  # held as int8 levels and each dimension's scale
        q8, scale = unpack_levels({"packed": q8, "bits": bits, "dim": len(d["key_scale"]),
                                   "scale": d["key_scale"]})
    x = q8.float() if scale is None else q8.float() * scale
    norms = x.norm(2, 1, keepdim=True).clamp_min(1e-12)  # F.normalize's own steps, kept for the rows
    keys = x / norms
    held = q8.dtype == torch.int8 and q8.shape == keys.shape
    return {"keys": keys, "q8": q8 if held else None, "norms": norms if held else None, "bits": bits,
            "scale": scale}
