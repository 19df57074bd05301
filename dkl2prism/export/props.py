"""PRISM property files for the exported models: ``product.props`` and ``induced.props``.

Two files because PRISM's syntax depends on the model type: an interval MDP needs both quantifiers
(``Pmaxmin`` = controller max, intervals min), an interval DTMC one (``Pmin`` = intervals min). Each file
has one property per line with a comment line saying what its answer is. PRISM prints one ``Result:`` per
property; ``-prop N`` selects the N-th, ``-exportvector FILE`` writes its value in every state.

What the answers are, per initial product state s (label ``init``), in terms of strategy.csv:
- ``induced.props`` 1: ``Pmin=? [ F "accept" ]`` on induced.tra: min over the intervals of P(F accept)
  under the strategy, ``truncated`` a failure: the exact value of which p_lo is a certified lower bound.
- ``induced.props`` 2: ``1 - Pmin=? [ F "fail" ]``: 1 − min over the intervals of P(F {reject, outside}),
  ``truncated`` not a failure: the exact value of which p_hi is a certified upper bound.
- ``product.props`` 1: ``Pmaxmin=? [ F "accept" ]`` on product.tra: the robust optimum, the best lower
  bound any strategy can guarantee; ≥ p_lo (strategy.csv's strategy is one of the strategies).
- ``product.props`` 2: ``Pmaxmax=? [ F "accept" ]``: the most any strategy reaches under the most favourable
  intervals; ≥ the induced model's max over the intervals of P(F accept).
Storm reads the same properties (without the ``1 -``) on the DRN files; see the README's "Exported files".
"""

from __future__ import annotations

from pathlib import Path

from dkl2prism.io.atomic import atomic_write_text

PRODUCT_PROPS = """\
// Properties of product.tra/.lab/.sta (interval MDP: controller quantifier first, then the intervals').
// Run with: prism -importmodel product.tra,lab,sta product.props -prop N -absolute -epsilon 1e-10 -maxiters 10000000
// 1. Robust optimum: max over strategies of min over the intervals of P(F accept); "truncated" counts as a
//    failure. At every initial state it is >= p_lo of strategy.csv.
Pmaxmin=? [ F "accept" ];

// 2. Optimistic optimum: max over strategies and intervals of P(F accept).
Pmaxmax=? [ F "accept" ];
"""

INDUCED_PROPS = """\
// Properties of induced.tra/.lab/.sta (interval DTMC: the product under strategy.csv's strategy).
// Run with: prism -importmodel induced.tra,lab,sta induced.props -prop N -absolute -epsilon 1e-12 -maxiters 10000000
// 1. p_lo: min over the intervals of P(F accept), "truncated" a failure. strategy.csv's p_lo is a certified
//    lower bound of this value (equal up to the certificate's tolerance).
Pmin=? [ F "accept" ];

// 2. p_hi: 1 - min over the intervals of P(F fail), fail = reject or outside ("truncated" is not a failure).
//    strategy.csv's p_hi is a certified upper bound of this value (equal up to the certificate's tolerance).
1 - Pmin=? [ F "fail" ];
"""


def write_props(directory: Path) -> list[Path]:
    out = [directory / "product.props", directory / "induced.props"]
    atomic_write_text(out[0], PRODUCT_PROPS)
    atomic_write_text(out[1], INDUCED_PROPS)
    return out
