"""Small IMDPs written by hand for tests: {state: {action: {successor: (lo, hi)}}}."""

from __future__ import annotations

import numpy as np

from dkl2prism.imdp import IMDP, SINK_ACTION


def imdp_from_rows(rows: dict, n_cells: int, props: dict, special: dict | None = None) -> IMDP:  # type: ignore[type-arg]
    """IMDP from {state: {action name: {succ: (lo, hi)}}} over ``n_cells`` cells and the ``special`` states
    (name → index) after them; ``props`` maps each proposition to its states. States without rows are
    absorbing (one self-loop, SINK_ACTION); actions are numbered in sorted order of their names."""
    special = special or {}
    n_states = n_cells + len(special)
    actions = sorted({a for acts in rows.values() for a in acts})
    row_group, row_action, row_ptr, col, lo, hi = [0], [], [0], [], [], []
    for s in range(n_states):
        acts = rows.get(s)
        items = sorted(acts.items(), key=lambda kv: actions.index(kv[0])) if acts else [(None, {s: (1.0, 1.0)})]
        for a, succ in items:
            row_action.append(SINK_ACTION if a is None else actions.index(a))
            for t in sorted(succ):
                col.append(t)
                lo.append(succ[t][0])
                hi.append(succ[t][1])
            row_ptr.append(len(col))
        row_group.append(len(row_action))
    names = sorted(props)
    return IMDP(
        n_states=n_states, action_names=tuple(actions), row_group=np.array(row_group), row_action=np.array(row_action),
        row_ptr=np.array(row_ptr), col=np.array(col), lo=np.array(lo), hi=np.array(hi),
        propositions=tuple(names), labels=tuple(np.array(sorted(props[p]), dtype=np.int64) for p in names),
        n_cells=n_cells, special_states=special,
    )
