"""LTLf → DFA through MONA (ltlf2dfa builds the MONA program, we run MONA and read its output).

ltlf2dfa's own ``to_dfa`` writes into its package directory, runs MONA through a shell and returns
``False`` on a time-out (docs/ltlf.md), so only its parser and ``MonaProgram`` are used here. MONA runs in a
private temporary directory with a time-out, and its textual output (not the sympy-simplified DOT) is parsed
into :class:`DFA`.

Letters: with propositions p_0 < p_1 < ... < p_{k-1} (sorted), the letter of a set P of true propositions is
the bitmask Σ_{p_i ∈ P} 2^i, so ``delta`` has 2^k columns.

MONA's automaton has an extra initial state (MONA state 0) that reads a dummy first symbol (its guard is all
``X``) and moves to the state in which the first real letter is read. Our ``initial`` is that state, so
``delta[initial, L(x_0)]`` is the state after reading the first label, as the product needs.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dkl2prism.errors import ConfigError, SpecError, ToolError

MAX_PROPOSITIONS = 16  # 2^k letters per DFA row; more is a mistake, not a specification


@dataclass(frozen=True)
class DFA:
    """A complete deterministic automaton over letters 0..2^k−1 (bit i ⇔ ``propositions[i]`` true)."""

    formula: str
    propositions: tuple[str, ...]
    n_states: int
    initial: int
    accepting: np.ndarray  # (n_states,) bool
    delta: np.ndarray  # (n_states, 2**k) int64

    def __post_init__(self) -> None:
        object.__setattr__(self, "accepting", np.asarray(self.accepting, dtype=bool))
        object.__setattr__(self, "delta", np.asarray(self.delta, dtype=np.int64))
        k, n = len(self.propositions), self.n_states
        if self.delta.shape != (n, 2**k) or self.accepting.shape != (n,):
            raise SpecError(f"DFA arrays have shapes {self.delta.shape}, {self.accepting.shape}; need ({n}, {2**k})")
        if n < 1 or not 0 <= self.initial < n or self.delta.min() < 0 or self.delta.max() >= n:
            raise SpecError("DFA states must be numbered 0..n_states-1 with a valid initial state")
        if list(self.propositions) != sorted(set(self.propositions)):
            raise SpecError(f"DFA propositions must be sorted and distinct, got {self.propositions}")

    @property
    def n_letters(self) -> int:
        return int(self.delta.shape[1])

    @property
    def absorbing_accepting(self) -> np.ndarray:
        """(n_states,) bool: accepting states that no letter leaves."""
        return self.accepting & np.all(self.delta == np.arange(self.n_states)[:, None], axis=1)

    @property
    def rejecting(self) -> np.ndarray:
        """(n_states,) bool: states from which no accepting state can be reached (for a minimal DFA: its
        non-accepting sink). Under the prefix semantics a run that enters one has failed for good."""
        can_accept = self.accepting.copy()
        while True:  # backward reachability; at most n_states rounds, the DFA is tiny
            grown = can_accept | can_accept[self.delta].any(axis=1)
            if np.array_equal(grown, can_accept):
                return ~can_accept
            can_accept = grown

    def letter_of(self, props: Iterable[str]) -> int:
        """The letter of a set of true propositions; propositions not in the formula are ignored."""
        true = set(props)
        return sum(1 << i for i, p in enumerate(self.propositions) if p in true)

    def step(self, state: int, props: Iterable[str]) -> int:
        return int(self.delta[state, self.letter_of(props)])


def ltlf_to_dfa(formula: str, available_props: Iterable[str], timeout_s: float = 30.0) -> DFA:
    """Translate an LTLf formula over the named regions into a :class:`DFA` with MONA.

    Raises SpecError for a syntax error (with the character position) or a proposition that names no region,
    ToolError when MONA is missing, times out or fails. Warns when the formula is trivial (no run can satisfy
    it, or every run does).
    """
    available = sorted(set(available_props))
    if not isinstance(timeout_s, (int, float)) or not timeout_s > 0:
        raise ConfigError(f"The MONA time-out must be a positive number of seconds. Got {timeout_s!r} instead.")
    parsed = _parse(formula)
    props = tuple(sorted(set(str(p) for p in parsed.find_labels())))
    unknown = [p for p in props if p not in available]
    if unknown:
        raise SpecError(
            f"formula {formula!r} uses proposition(s) {', '.join(repr(p) for p in unknown)} that name no region; "
            f"the regions are: {', '.join(available) if available else '(none)'}"
        )
    if len(props) > MAX_PROPOSITIONS:
        raise SpecError(f"formula {formula!r} has {len(props)} propositions; at most {MAX_PROPOSITIONS} are supported")
    mona_output = _run_mona(_mona_program(parsed), timeout_s)
    dfa = _dfa_from_mona(formula, props, mona_output)
    _warn_if_trivial(dfa)
    return dfa


# -- parsing ------------------------------------------------------------------------------------------


def _parse(formula: str):  # type: ignore[no-untyped-def]
    import lark
    from ltlf2dfa.parser.ltlf import LTLfParser

    if not isinstance(formula, str) or not formula.strip():
        raise SpecError("the LTLf formula is empty; write e.g. 'G(!b) & F(a)'")
    try:
        return LTLfParser()(formula)
    except lark.exceptions.UnexpectedInput as exc:
        token = getattr(exc, "token", None)
        at_end = token is not None and getattr(token, "type", "") == "$END"
        pos = len(formula) if at_end else max(int(getattr(exc, "pos_in_stream", 0) or 0), 0)
        where = "at the end of the formula" if at_end else f"at character {pos} ({formula[pos:pos + 10]!r})"
        raise SpecError(
            f"syntax error in LTLf formula {formula!r} {where}:\n  {formula}\n  {' ' * pos}^\n"
            "propositions are lower-case names ([a-z][a-z0-9_]*); operators: ! & | -> <-> X WX F G U R, "
            "true, false, last"
        ) from None
    except Exception as exc:  # ltlf2dfa's own ParsingError and friends
        raise SpecError(f"cannot parse LTLf formula {formula!r}: {exc}") from None


def _mona_program(parsed) -> str:  # type: ignore[no-untyped-def]
    from ltlf2dfa.ltlf2dfa import MonaProgram

    return str(MonaProgram(parsed).mona_program())


# -- MONA -----------------------------------------------------------------------------------------------


def _run_mona(program: str, timeout_s: float) -> str:
    exe = shutil.which("mona")
    if exe is None:
        raise ToolError("mona is not installed: apt-get install -y mona")
    with tempfile.TemporaryDirectory(prefix="dkl2prism-mona-") as tmp:
        path = Path(tmp) / "formula.mona"
        path.write_text(program, encoding="utf-8")
        try:
            proc = subprocess.run(
                [exe, "-q", "-u", "-w", str(path)], capture_output=True, text=True, timeout=timeout_s, check=False
            )
        except subprocess.TimeoutExpired:
            raise ToolError(
                f"MONA did not finish within {timeout_s:g} s; simplify the formula or raise the time-out"
            ) from None
        except OSError as exc:
            raise ToolError(f"cannot run MONA ({exe}): {exc}") from None
    if proc.returncode != 0 or "Transitions:" not in proc.stdout:
        raise ToolError(f"MONA failed (exit code {proc.returncode}): {(proc.stderr or proc.stdout).strip()[:500]}")
    return proc.stdout


_FREE_VARS = re.compile(r"DFA for formula with free variables:[ \t]*(.*)$", re.MULTILINE)
_INITIAL = re.compile(r"^Initial state:\s*(\d+)\s*$", re.MULTILINE)
_ACCEPTING = re.compile(r"^Accepting states:[ \t]*(.*)$", re.MULTILINE)
_N_STATES = re.compile(r"^Automaton has (\d+) states?", re.MULTILINE)
_TRANSITION = re.compile(r"^State (\d+):\s*([01X]*)\s*->\s*state (\d+)\s*$", re.MULTILINE)


def _dfa_from_mona(formula: str, props: tuple[str, ...], out: str) -> DFA:
    """Read MONA's automaton: free variables (upper-cased propositions), initial state, accepting states and
    transitions ``State i: GUARD -> state j`` (one character 0/1/X per free variable)."""
    m_vars, m_init, m_acc, m_n = (r.search(out) for r in (_FREE_VARS, _INITIAL, _ACCEPTING, _N_STATES))
    if m_vars is None or m_init is None or m_acc is None or m_n is None:
        raise ToolError(f"cannot read MONA's output for {formula!r}:\n{out[:500]}")
    mona_vars = m_vars.group(1).split()
    upper = {p.upper(): i for i, p in enumerate(props)}
    if sorted(mona_vars) != sorted(upper):
        raise ToolError(f"MONA's free variables {mona_vars} do not match the formula's propositions {list(props)}")
    bit_of_var = np.array([upper[v] for v in mona_vars], dtype=np.int64)
    n_mona = int(m_n.group(1))
    k = len(props)
    letters = np.arange(2**k, dtype=np.int64)
    # truth of each MONA variable in each letter: (n_vars, 2^k)
    var_true = (letters[None, :] >> bit_of_var[:, None]) & 1 if k else np.zeros((0, 1), dtype=np.int64)
    mona_delta = np.full((n_mona, 2**k), -1, dtype=np.int64)
    for src_s, guard, dst_s in _TRANSITION.findall(out):
        src, dst = int(src_s), int(dst_s)
        if len(guard) != len(mona_vars) or not (0 <= src < n_mona and 0 <= dst < n_mona):
            raise ToolError(f"unexpected MONA transition 'State {src_s}: {guard} -> state {dst_s}'")
        match = np.ones(2**k, dtype=bool)
        for v, ch in enumerate(guard):
            if ch != "X":
                match &= var_true[v] == int(ch)
        if np.any(mona_delta[src, match] >= 0):
            raise ToolError(f"MONA's transitions overlap at state {src}")
        mona_delta[src, match] = dst
    if np.any(mona_delta < 0):
        raise ToolError("MONA's transition table is incomplete")
    mona_init = int(m_init.group(1))
    first = np.unique(mona_delta[mona_init])
    if first.size != 1:
        raise ToolError("MONA's initial state does not read a dummy symbol as expected (ltlf2dfa encoding)")
    mona_accepting = np.zeros(n_mona, dtype=bool)
    mona_accepting[[int(s) for s in m_acc.group(1).split()]] = True

    # keep the states reachable from the state after the dummy symbol, numbered in BFS order from 0
    start = int(first[0])
    order = [start]
    seen = {start}
    for s in order:  # tiny graph (the DFA), a plain BFS is clearest
        for t in mona_delta[s].tolist():
            if t not in seen:
                seen.add(t)
                order.append(t)
    new_index = np.full(n_mona, -1, dtype=np.int64)
    new_index[order] = np.arange(len(order))
    return DFA(
        formula=formula,
        propositions=props,
        n_states=len(order),
        initial=0,
        accepting=mona_accepting[order],
        delta=new_index[mona_delta[order]],
    )


def _warn_if_trivial(dfa: DFA) -> None:
    """Under the prefix semantics a run succeeds once it visits an accepting state. The formula is trivial if
    no accepting state is reachable after a first letter (nothing satisfies it) or if no run can avoid the
    accepting states forever (everything satisfies it)."""
    after_first = np.unique(dfa.delta[dfa.initial])
    if dfa.rejecting[after_first].all():
        warnings.warn(
            f"LTLf formula {dfa.formula!r} is unsatisfiable: no trace satisfies it, every probability will be 0",
            stacklevel=3,
        )
        return
    # states that can avoid acceptance forever: greatest set of non-accepting states with a successor inside
    avoid = ~dfa.accepting
    while True:
        keep = avoid & avoid[dfa.delta].any(axis=1)
        if np.array_equal(keep, avoid):
            break
        avoid = keep
    if not avoid[after_first].any():
        warnings.warn(
            f"LTLf formula {dfa.formula!r} is satisfied by every trace: every probability will be 1",
            stacklevel=3,
        )
