"""``dkl2prism check RUN/product.drn``: read an exported product back and verify its strategy's bounds.

A product file is recognised by its ``//# dkl2prism-product`` line (models.py). The strategy and the bounds
come from the ``strategy.csv`` beside it. The product is rebuilt from the file alone (its ``//#`` metadata
fixes the action order; the sinks are states 0..3 as the labels say) and the strategy's rows are taken from
strategy.csv's actions. Then, on the interval DTMC of those rows:

1. strategy.csv's bounds are checked *as certificates*, with no repair
   (:func:`~dkl2prism.synthesis.certified.check_lower_certificate`): p_lo against P(F accept), and
   1 − p_hi, rounded down, against P(F fail). Passing proves p_lo ≤ min over the intervals of P(F accept)
   and p_hi ≥ 1 − min over the intervals of P(F fail) (certified.py's lemma), i.e. the file's numbers are
   sound for this very file, whatever computed them. 1 − p_hi rounded down: ``d = fl(1 − p_hi)`` and its
   exact error ``e = (1 − d) − p_hi`` (Fast2Sum, exact as 1 ≥ p_hi); ``e < 0`` means d is above 1 − p_hi
   and the next double below d is taken.
2. the exact values are computed independently, by nature's policy iteration on the chain
   (:func:`~dkl2prism.synthesis.certified.evaluate`: estimates, not bounds), and compared with strategy.csv
   at the initial states (label ``init``): how tight the file's bounds are.

The check passes when (1) holds; the tightness (2) is reported, with a warning line above AGREE_TOLERANCE.
If (1) fails it is an error naming the state where a bound claims too much.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dkl2prism.errors import Dkl2PrismError
from dkl2prism.export.models import LABEL_STATES, PRODUCT_META_VERSION
from dkl2prism.spec.product import N_SINKS, Product

AGREE_TOLERANCE = 1e-8  # above this, the report warns that the bounds are looser than the values
META_MARK = "//# dkl2prism-product "
HEAD_BYTES = 1 << 16  # the metadata sits in the first lines; never read a large model for this test


def product_metadata(path: Path) -> dict[str, str] | None:
    """The ``//#`` metadata of an exported product/induced DRN file, or None if ``path`` is not one."""
    try:
        with open(path, "rb") as f:
            head = f.read(HEAD_BYTES).decode("utf-8", errors="replace")
    except OSError:
        return None
    if META_MARK not in head:
        return None
    meta: dict[str, str] = {}
    for line in head.splitlines():
        if line.startswith("@"):
            break
        if line.startswith("//# "):
            key, _, value = line[4:].partition(" ")
            meta[key] = value.strip()
    return meta


def check_product(path: Path, meta: dict[str, str], formula: str | None, json_out: Path | None) -> str:
    from dkl2prism.export.strategy import read_strategy_csv
    from dkl2prism.imdp.drn import read_drn
    from dkl2prism.io.atomic import write_json

    try:
        version = int(meta.get("dkl2prism-product", ""))
        n_cells, n_dfa = int(meta["product-cells"]), int(meta["product-dfa-states"])
    except (KeyError, ValueError):
        raise Dkl2PrismError(f"{path}: malformed '//# dkl2prism-product' metadata; export the run again") from None
    if version > PRODUCT_META_VERSION:
        raise Dkl2PrismError(f"{path} was written by a newer dkl2prism (product format {version}); upgrade dkl2prism")
    if meta.get("kind") != "product":
        raise Dkl2PrismError(f"{path} is the {meta.get('kind')!r} model, not the product: give the product.drn "
                             "written beside it (strategy.csv refers to the product's choices)")
    stored = " ".join(meta.get("formula", "").split())
    if formula is not None and " ".join(formula.split()) != stored:
        raise Dkl2PrismError(f"{path} is a product for the formula {stored!r}, not {formula!r}; leave out --formula "
                             "to check it")
    imdp = read_drn(path)
    for name, states in LABEL_STATES.items():
        if name not in imdp.propositions or not np.array_equal(imdp.labels[imdp.propositions.index(name)], states):
            raise Dkl2PrismError(f"{path}: label {name!r} must be on states {list(states)} only, as dkl2prism "
                                 "writes products; export the run again")
    csv_path = path.parent / "strategy.csv"
    csv = read_strategy_csv(csv_path, imdp.action_names)
    S = imdp.n_states
    if not np.array_equal(csv["state"], np.arange(S)):
        raise Dkl2PrismError(f"{csv_path} must list the {S} states of {path.name} in order, one per line; "
                             "export the run again")
    initial = np.flatnonzero(csv["initial"] != 0)
    product = Product(
        n_states=S, action_names=imdp.action_names, row_group=imdp.row_group, row_action=imdp.row_action,
        row_ptr=imdp.row_ptr, col=imdp.col, lo=imdp.lo, hi=imdp.hi, pair_cell=csv["cell"],
        pair_dfa=csv["dfa_state"], initial_state_of_cell=initial, n_cells=n_cells, n_dfa_states=n_dfa,
        dfa_propositions=(),
    )
    lo_csv, hi_csv = csv["p_lo"], csv["p_hi"]
    chain, lumped = strategy_chain(product, csv["action"])
    bad_state = first_failing_certificate(chain, lumped, lo_csv, hi_csv)
    est_lo, est_hi = estimated_values(chain, lumped, lo_csv)
    d_lo, d_hi = est_lo[initial] - lo_csv[initial], est_hi[initial] - hi_csv[initial]
    worst = float(max(np.abs(d_lo).max(initial=0.0), np.abs(d_hi).max(initial=0.0)))
    if json_out is not None:
        record: dict[str, Any] = {"state": initial, "p_lo": lo_csv[initial], "p_hi": hi_csv[initial],
                                  "p_lo_estimate": est_lo[initial], "p_hi_estimate": est_hi[initial],
                                  "certified": bad_state is None, "max_abs_difference": worst}
        write_json(json_out, record)
    if bad_state is not None:
        s = bad_state
        raise Dkl2PrismError(f"{path}: strategy.csv's bounds [{lo_csv[s]:.12g}, {hi_csv[s]:.12g}] at state {s} do not "
                             f"pass the certificate check (the strategy's values there are about [{est_lo[s]:.12g}, "
                             f"{est_hi[s]:.12g}]): the files do not belong together; export the run again")
    lines = [f"{path}: product IMDP x DFA for {stored!r}: {S} states ({S - N_SINKS} pairs), {imdp.n_rows} choices, "
             f"{imdp.n_transitions} transitions",
             f"strategy.csv: p_lo and p_hi pass the certificate check on this product (sound for it); at the "
             f"{initial.size} initial states they are within {worst:.2e} of the strategy's values computed here",
             f"initial states: p_lo in [{lo_csv[initial].min(initial=1.0):.6f}, "
             f"{lo_csv[initial].max(initial=0.0):.6f}], p_hi in [{hi_csv[initial].min(initial=1.0):.6f}, "
             f"{hi_csv[initial].max(initial=0.0):.6f}]"]
    if worst > AGREE_TOLERANCE:
        lines.append(f"WARNING: the bounds are sound but looser than {AGREE_TOLERANCE:g} somewhere")
    if initial.size <= 20:
        lines += [f"  state {s} (cell {csv['cell'][s]}, DFA state {csv['dfa_state'][s]}): [{lo_csv[s]:.10f}, "
                  f"{hi_csv[s]:.10f}]" for s in initial.tolist()]
    return "\n".join(lines)


def one_minus_down(x: np.ndarray) -> np.ndarray:
    """The largest double ≤ 1 − x for x ∈ [0, 1] (see the module docstring)."""
    d = 1.0 - x
    err = (1.0 - d) - x  # exact (Fast2Sum with |1| ≥ |x|): 1 − x = d + err
    return np.where(err < 0, np.nextafter(d, -np.inf), d).clip(0.0, 1.0)


def strategy_chain(product: Product, action: np.ndarray) -> tuple[Any, Product]:
    """The strategy's interval DTMC (certified.py's Rows) on the product with its zero lower bounds lumped, as
    synthesis evaluates it, and that product."""
    from dkl2prism.export.bundle import strategy_rows
    from dkl2prism.synthesis import lump_zero_lower_bounds
    from dkl2prism.synthesis.bellman import Rows
    from dkl2prism.synthesis.certified import induced_rows

    lumped, _ = lump_zero_lower_bounds(product)
    return induced_rows(Rows.of(lumped), strategy_rows(lumped, action)), lumped


def first_failing_certificate(chain: Any, product: Product, p_lo: np.ndarray, p_hi: np.ndarray) -> int | None:
    """None if p_lo and 1 − p_hi (rounded down) pass the lower-bound certificate on ``chain`` (then both are
    sound bounds, module docstring); else a state where one of them fails it."""
    from dkl2prism.synthesis.bellman import greedy, min_lower
    from dkl2prism.synthesis.certified import check_lower_certificate, reaches

    n = product.n_states
    fail = np.sort(product.fail_states)
    v_fail = one_minus_down(np.asarray(p_hi, dtype=np.float64))
    v_fail[fail] = 1.0  # p_hi = 0 there by definition: P(F fail) = 1 exactly
    for target, v in ((np.array([product.accept]), np.asarray(p_lo, dtype=np.float64)), (fail, v_fail)):
        if check_lower_certificate(chain, n, target, v):
            continue
        # name a state for the message: one that breaks a condition of the certificate
        is_target = np.zeros(n, dtype=bool)
        is_target[target] = True
        in_q = reaches(chain, n, target) & ~is_target
        bad = ~np.isfinite(v) | (v < 0) | (v > 1) | (is_target & (v != 1.0)) | (~in_q & ~is_target & (v != 0.0))
        if not bad.any():
            bad = in_q & (v > 0) & (min_lower(chain, v, greedy(chain, v).lam) < v)
        return int(np.argmax(bad)) if bad.any() else 0
    return None


def estimated_values(chain: Any, product: Product, guess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nature's policy iteration: estimates (not bounds) of min P(F accept) and 1 − min P(F fail)."""
    from dkl2prism.synthesis.certified import evaluate

    n = product.n_states
    ev_accept, _ = evaluate(chain, n, np.array([product.accept]), guess)
    ev_fail, _ = evaluate(chain, n, np.sort(product.fail_states), 1.0 - ev_accept.values)
    return ev_accept.values, 1.0 - ev_fail.values


def check_file(path: Path, formula: str | None, precision: float, json_out: Path | None) -> str:
    """Robust LTLf query with Storm on someone else's IMDP file; on a product exported by ``dkl2prism export``
    (product.drn), the strategy's bounds re-certified against the strategy.csv beside it."""
    from dkl2prism.io.atomic import write_json
    from dkl2prism.synthesis import check_imdp

    if not path.is_file():
        raise Dkl2PrismError(f"{path} does not exist")
    meta = product_metadata(path) if path.suffix == ".drn" else None
    if meta is not None:
        return check_product(path, meta, formula, json_out)
    if formula is None:
        raise Dkl2PrismError(f"{path} is not a product exported by dkl2prism: give the formula with --formula")
    if path.suffix == ".drn":
        from dkl2prism.imdp.drn import read_drn

        imdp = read_drn(path)
    elif path.suffix in (".tra", ".lab", ".sta"):
        from dkl2prism.imdp.prism import read_prism

        imdp = read_prism(path.with_suffix(""))
    else:
        raise Dkl2PrismError(f"{path}: unknown IMDP file type '{path.suffix}'; give a .drn or .tra file")
    res = check_imdp(imdp, formula, precision=precision)
    lo, hi, star = np.asarray(res.cell_p_lo), np.asarray(res.cell_p_hi), np.asarray(res.cell_p_star)
    record = res.record()
    if record["certified"]:
        cert = (f"synthesis: {record['method']}; optimality gap p* - p_lo max {record['optimality_gap_max']:.2e}, "
                f"mean {record['optimality_gap_mean']:.2e}; {record['strategy_iterations']} strategy iteration(s), "
                f"Storm precision {record['storm_precision']:g}")
    else:
        cert = f"synthesis NOT certified: {record['method']}"
    lines = [f"{path}: {imdp.n_states} states, {imdp.n_rows} choices, {imdp.n_transitions} transitions",
             f"formula {formula}: over the {len(lo)} non-special states p_lo in [{np.nanmin(lo):.6f}, "
             f"{np.nanmax(lo):.6f}], p_hi in [{np.nanmin(hi):.6f}, {np.nanmax(hi):.6f}]", cert]
    if imdp.n_states <= 20:
        for s in range(len(lo)):
            lines.append(f"  state {s}: [{lo[s]:.6f}, {hi[s]:.6f}], p* {star[s]:.6f}")
    if json_out is not None:
        write_json(json_out, {"p_lo": lo, "p_hi": hi, "p_star": star, "action": np.asarray(res.cell_action),
                                 "synthesis": record})
    return "\n".join(lines)
