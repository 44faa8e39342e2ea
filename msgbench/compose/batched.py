"""Evaluating F stream fields at once: the one place that picks how (docs/design.md, "Speed").

Modes:

- ``loop``: one call per stream, each batched over B x K. The default: measured by
  ``python benchmarks/inference.py --eval-modes`` on the 2-core CPU (busy), one evaluation
  of two default UNets took 4.2 ms in a loop vs 13.1 ms under vmap at K = 1, and 21.9 vs
  24.6 ms at K = 16.
- ``vmap``: ``torch.func.vmap`` over the streams' stacked parameters; needs every field
  to be a :class:`~msgbench.compose.streams.ModelField` of one architecture.

A grouped network (F UNets fused into grouped convolutions) is not built: it needs its
own UNet forward, and vmap, which does the same batching generically, already loses.
"""

from __future__ import annotations

import copy

import torch

from msgbench.compose.streams import FieldOut, ModelField

EVAL_MODES = ("loop", "vmap")
EVAL_MODE = "loop"


def evaluate_fields(streams, z: torch.Tensor, t: torch.Tensor, mode: str = EVAL_MODE, *,
                    heads: tuple[str, ...] = ("progress", "logvar"), velocity: bool = True):
    """Every stream's field at its own model-unit state.

    Args:
        streams: F FrameStreams.
        z: (B, K, T, F, 8) model-unit states; stream f reads z[..., f, :].
        t: scalar flow time (tensor).
        mode: one of :data:`EVAL_MODES`.
        heads: which heads to collect, of "progress" and "logvar"; the others come back None.
        velocity: False: only the heads are wanted; fields with a ``heads`` method (a
            ModelField) then skip their velocity network, and velocity comes back None.

    Returns:
        velocity (B, K, T, F, 7) model units, progress (B, K, T, F) or None, logvar
        (B, K, T, F, L) or None, all in z's dtype.
    """
    if not velocity:
        outs = [s.field.heads(z[..., f, :], t) if hasattr(s.field, "heads") else s.field(z[..., f, :], t)
                for f, s in enumerate(streams)]
        return (None, *_heads(outs, z.dtype, heads))
    if mode == "loop":
        outs = [s.field(z[..., f, :], t) for f, s in enumerate(streams)]
    elif mode == "vmap":
        outs = _vmap_fields([s.field for s in streams], z, t)
    else:
        raise ValueError(f"unknown evaluation mode {mode!r}; allowed: {', '.join(EVAL_MODES)}")
    return (torch.stack([o.velocity for o in outs], dim=-2).to(z.dtype), *_heads(outs, z.dtype, heads))


def _heads(outs: list[FieldOut], dt: torch.dtype, heads: tuple[str, ...]):
    prog = lv = None
    if "progress" in heads and all(o.progress is not None for o in outs):
        prog = torch.stack([o.progress for o in outs], -1).to(dt)
    if "logvar" in heads and all(o.logvar is not None for o in outs):
        lv = torch.stack([o.logvar for o in outs], -2).to(dt)
    return prog, lv


_STACKED: dict = {}  # (model ids, parameter versions) -> stacked parameters; the last few only


def _stacked(models):
    params = [p for m in models for p in m.parameters()]
    key = (tuple(id(m) for m in models), tuple(p._version for p in params))
    if key not in _STACKED:
        if len(_STACKED) >= 4:
            _STACKED.pop(next(iter(_STACKED)))
        p, b = torch.func.stack_module_state(list(models))
        _STACKED[key] = (p, b, copy.deepcopy(models[0]).to("meta"))
    return _STACKED[key]


def _vmap_fields(fields, z: torch.Tensor, t: torch.Tensor) -> list[FieldOut]:
    if not all(isinstance(f, ModelField) for f in fields):
        raise ValueError("vmap evaluation needs every stream to wrap a StreamModel (ModelField)")
    models = [f.model for f in fields]
    if len({(type(m), repr(m.cfg)) for m in models}) > 1:
        raise ValueError("vmap evaluation needs streams of one architecture")
    params, buffers, base = _stacked(models)
    B, K, T, F = z.shape[:4]
    dt = next(models[0].parameters()).dtype
    zs = z.movedim(-2, 0).reshape(F, B * K, T, z.shape[-1]).to(dt)
    cs = torch.stack([f.conditions(B, K) for f in fields]).to(dt)

    def one(p, b, zf, cf):
        out = torch.func.functional_call(base, (p, b), (zf, t, cf))
        return out.velocity, out.progress, out.logvar

    v, prog, lv = torch.vmap(one)(params, buffers, zs, cs)
    return [FieldOut(v[f].reshape(B, K, T, 7), prog[f].reshape(B, K, T), lv[f].reshape(B, K, T, -1))
            for f in range(F)]
