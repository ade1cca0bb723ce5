"""Matmul and convolution FLOPs of a function, counted on its jaxpr (the numerator of MFU).

XLA's cost analysis is no good for MFU: on GPU the compiled module's
matmuls become cuBLAS / cuDNN custom calls that it does not count (it gave
1.4 TFLOP for a ``gpu`` SVA step), and the lowered module's figure depends
on the backend that lowered it. Counting ``dot_general`` and
``conv_general_dilated`` in the traced program is backend-independent and
is what "model FLOPs" means: 2 multiply-adds per MAC, elementwise work and
attention softmax left out, loops multiplied by their trip count.
"""

from __future__ import annotations

import math
import re
from typing import Any, Callable

import jax
from jax.extend import core as jcore

Array = Any


def _dot_flops(eqn) -> int:
    lhs, rhs = (v.aval.shape for v in eqn.invars[:2])
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    contract = math.prod(lhs[d] for d in lc)
    batch = math.prod(lhs[d] for d in lb)
    lhs_free = math.prod(s for d, s in enumerate(lhs) if d not in lc and d not in lb)
    rhs_free = math.prod(s for d, s in enumerate(rhs) if d not in rc and d not in rb)
    return 2 * batch * contract * lhs_free * rhs_free


def _conv_flops(eqn) -> int:
    rhs = eqn.invars[1].aval.shape
    out = eqn.outvars[0].aval.shape
    dn = eqn.params["dimension_numbers"]
    # rhs_spec = (out feature dim, in feature dim, spatial dims...)
    spec = dn.rhs_spec
    kernel_in = rhs[spec[1]]
    kernel_spatial = math.prod(rhs[d] for d in spec[2:])
    return 2 * math.prod(out) * kernel_in * kernel_spatial


def _sub_jaxprs(eqn):
    """(jaxpr, multiplier) of every sub-program of ``eqn``."""
    p = eqn.params
    name = eqn.primitive.name
    if name == "scan":
        return [(p["jaxpr"].jaxpr, int(p["length"]))]
    if name == "cond":
        # Only one branch runs: count the most expensive.
        return [(max((b.jaxpr for b in p["branches"]), key=jaxpr_flops), 1)]
    if name == "while":
        # The trip count is data-dependent: count one iteration of the body (callers pass fixed-length loops
        # as scans / fori_loops with static bounds, which lower to scan).
        return [(p["body_jaxpr"].jaxpr, 1), (p["cond_jaxpr"].jaxpr, 1)]
    subs = []
    for value in p.values():
        if isinstance(value, jcore.ClosedJaxpr):
            subs.append((value.jaxpr, 1))
        elif isinstance(value, jcore.Jaxpr):
            subs.append((value, 1))
    return subs


def _matmul_eqns(jaxpr, scope: str = "", mult: int = 1):
    """(FLOPs, name stack) of every matmul and convolution of ``jaxpr``, loops multiplied by their trips."""
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        stack = "/".join(filter(None, (scope, str(eqn.source_info.name_stack))))
        if name == "dot_general":
            yield mult * _dot_flops(eqn), stack
        elif name == "conv_general_dilated":
            yield mult * _conv_flops(eqn), stack
        else:
            for sub, m in _sub_jaxprs(eqn):
                yield from _matmul_eqns(sub, stack, mult * m)


def jaxpr_flops(jaxpr) -> int:
    return sum(f for f, _ in _matmul_eqns(jaxpr))


_TRANSFORM = re.compile(r"^(\w+)\((.*)\)$")  # jvp(SVANet), transpose(jvp(SVANet)), ...


def scope_of(name_stack: str, depth: int) -> tuple[str, bool]:
    """A name stack -> (its first ``depth`` module names, whether it is in a backward pass).

    Flax modules name the stack (``transpose(jvp(SVANet))/encoder_0/attn/qkv``); autodiff wraps names
    in ``jvp(...)`` and ``transpose(...)``, which are removed, a ``transpose`` marking the backward pass.
    """
    names, backward = [], False
    for part in name_stack.split("/"):
        while (m := _TRANSFORM.match(part)):
            backward |= m.group(1) == "transpose"
            part = m.group(2)
        if part:
            names.append(part)
    return "/".join(names[:depth]) or "(top level)", backward


def flops_by_scope(fn: Callable, *args, depth: int = 2, **kwargs) -> dict[str, dict[str, int]]:
    """Matmul + convolution FLOPs of one call of ``fn`` by module scope (first ``depth`` names) and pass:
    ``{scope: {"forward": F, "backward": B}}``, largest first. The totals add up to :func:`count_flops`."""
    closed = jax.make_jaxpr(fn)(*args, **kwargs)
    out: dict[str, dict[str, int]] = {}
    for flops, stack in _matmul_eqns(closed.jaxpr):
        scope, backward = scope_of(stack, depth)
        row = out.setdefault(scope, {"forward": 0, "backward": 0})
        row["backward" if backward else "forward"] += flops
    return dict(sorted(out.items(), key=lambda kv: -sum(kv[1].values())))


def count_flops(fn: Callable, *args, **kwargs) -> int:
    """Matmul + convolution FLOPs of one call ``fn(*args, **kwargs)`` (abstract: nothing is computed)."""
    closed = jax.make_jaxpr(fn)(*args, **kwargs)
    return jaxpr_flops(closed.jaxpr)


__all__ = ["count_flops", "flops_by_scope", "jaxpr_flops", "scope_of"]
