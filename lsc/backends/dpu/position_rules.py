"""The fix-position rules of the DPU's activation unit: one fact that the lowering checks
(``lowering.check_conv_shifts``, ``standalone_act``) and the quantizer satisfies (the DPU's
``QuantScheme.act_rules``, read by ``lsc.calib.qdq.resolve_positions``).

With ``o`` the activation's output position (``act_pos``), ``P`` the position of the exact
value it reads (a conv's accumulator, ``wpos + ipos`` moved by a finer bias; a standalone ACT's
``ipos + shift_in``) and the rounding shift ``c = P − o >= 0`` (docs/isa.md, the activation
table and its operand rules):

- hard-swish / hard-sigmoid (act 4 / 5) keep ``g = min(HS_GUARD, c)`` guard bits and need
  ``o + g >= 0`` so that ``3·2^(o+g)`` is an integer. As ``o + g = min(o + HS_GUARD, P)`` this
  is ``o >= −HS_GUARD`` and ``P >= 0``. ``o <= 31``: act_pos is a 6-bit signed field
  (isa.py, CONV word 7 and ACT word 4).
- relu6 (act 2) clips at ``6·2^P`` in the accumulator domain: ``0 <= P <= 40`` (the lower
  bound makes ``6·2^P`` an integer; the upper one is an lsc assumption of the simulator's
  exact int64 accumulator arithmetic, no PG338 / UG1414 figure).
- standalone (ACT, ``P = ipos + shift_in``, ``c = P − o >= 0``): ``shift_in`` is a 5-bit
  field (isa.py, ACT word 4), so ``o − ipos <= SHIFT_IN_MAX`` for every activation, and the
  accumulator rule ``P >= 0`` (hard ones, relu6) needs ``ipos >= −SHIFT_IN_MAX``.
"""

from __future__ import annotations

from lsc.backends.base import ANY_TENSOR, ActPositionRule
from lsc.backends.dpu import isa
from lsc.backends.dpu.act import Act
from lsc.backends.dpu.kernels import HS_GUARD

ACT_POS_MAX = 31            # act_pos: 6-bit signed field (isa.py)
SHIFT_IN_MAX = 31           # ACT shift_in: 5-bit field (isa.py)
RELU6_ACC_MAX = 40          # lsc assumption (see the module doc)

_HARD = ActPositionRule(out=(-HS_GUARD, ACT_POS_MAX), acc=(0, None), inp=(-SHIFT_IN_MAX, None),
                       in_shift_max=SHIFT_IN_MAX)
_PLAIN = ActPositionRule(in_shift_max=SHIFT_IN_MAX)
RULES: dict[Act, ActPositionRule] = {
    Act.HARDSWISH: _HARD,
    Act.HARDSIGMOID: _HARD,
    Act.RELU6: ActPositionRule(acc=(0, RELU6_ACC_MAX), inp=(-SHIFT_IN_MAX, None),
                               in_shift_max=SHIFT_IN_MAX),
    Act.RELU: _PLAIN,
    Act.LEAKY: _PLAIN,
}

#: The same rules keyed by the ONNX op type the quantizer sees (the fused ``Clip`` is
#: Clip(0, 6)): what the DPU's QuantScheme declares.
BY_OP_TYPE: dict[str, ActPositionRule] = {
    "HardSwish": RULES[Act.HARDSWISH], "HardSigmoid": RULES[Act.HARDSIGMOID],
    "Clip": RULES[Act.RELU6], "Relu": RULES[Act.RELU], "LeakyRelu": RULES[Act.LEAKY],
    # the eltwise engine's multiply: shift_out = apos + bpos − opos (lowering.elew_shifts)
    "Mul": ActPositionRule(product_shift=isa.ELEW_SHIFT_OUT),
    # every tensor's position is a 6-bit signed field of some instruction (act_pos, isa.py)
    ANY_TENSOR: ActPositionRule(out=(-ACT_POS_MAX - 1, ACT_POS_MAX)),
}


def describe(act: Act) -> str:
    """One line naming ``act``'s rule, for the lowering's skip reasons."""
    r = RULES[act]
    parts = []
    if r.out != (None, None):
        parts.append(f"output position in [{_b(r.out[0], '-inf')}, {_b(r.out[1], 'inf')}]")
    if r.acc != (None, None):
        parts.append(f"accumulator position in [{_b(r.acc[0], '-inf')}, {_b(r.acc[1], 'inf')}]")
    return f"{act.label} needs " + " and ".join(parts)


def _b(v: int | None, unbounded: str) -> str:
    return unbounded if v is None else str(v)
