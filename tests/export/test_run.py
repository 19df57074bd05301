"""`dkl2prism export --format all` writes the product, the strategy, the induced interval DTMC and PRISM
properties from which Storm and PRISM reproduce the run's certified p̌ and p̂ (issue 13).

One small run (tests/fixtures/tiny.toml on a 0.25 grid: sys2d, plain GP, 256 cells, 228 product states) is
exported once per module; every file is read back (our readers, stormpy, PRISM through tests/prism_cli.py,
which skips where PRISM is absent) and the values are compared with strategy.csv / controller.npz.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from dkl2prism.cli import EXIT_BAD_INPUT, main
from dkl2prism.export import load_bundle
from dkl2prism.export.check import one_minus_down
from dkl2prism.export.strategy import read_strategy_csv
from dkl2prism.imdp.drn import read_drn
from dkl2prism.io.rundir import LOCK
from dkl2prism.strategy import StrategyTables
from tests.paths import TINY
from tests.prism_cli import require_prism, run_prism

PRODUCT_FILES = ("product.drn", "product.tra", "product.lab", "product.sta", "product.props")
INDUCED_FILES = ("induced.drn", "induced.tra", "induced.lab", "induced.sta", "induced.props")
STRATEGY_FILES = ("strategy.csv", "strategy.sched")
AGREE = 1e-8
PRISM_TIGHT = ["-absolute", "-epsilon", "1e-12", "-maxiters", "10000000"]


def cli(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def files_under(path: Path) -> dict[str, int]:
    """Every file's modification time, the run directory's lock file aside (a writer takes the lock)."""
    return {p.relative_to(path).as_posix(): p.stat().st_mtime_ns for p in sorted(path.rglob("*"))
            if p.is_file() and p.name != LOCK}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny task on a 0.25 grid: 256 cells, 228 product states, p̌ strictly between 0 and 1 at many cells
    (on the 0.5 grid every p̌ is 0 or 1, which would make the value checks trivial); ≈ 10 s."""
    base = tmp_path_factory.mktemp("run")
    text = TINY.read_text()
    assert "grid_step = [0.5, 0.5]" in text
    task = base / "task.toml"
    task.write_text(text.replace("grid_step = [0.5, 0.5]", "grid_step = [0.25, 0.25]"))
    out = base / "tiny"
    assert main(["--quiet", "run", str(task), "--out", str(out), "--no-plots"]) == 0
    return out


@pytest.fixture(scope="module")
def exported(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    dest = tmp_path_factory.mktemp("exp")
    assert main(["--quiet", "export", str(run_dir), "--format", "all", "--to", str(dest)]) == 0
    return dest


@pytest.fixture(scope="module")
def padded(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    dest = tmp_path_factory.mktemp("pad")
    assert main(["--quiet", "export", str(run_dir), "--format", "all", "--to", str(dest), "--pad-choices"]) == 0
    return dest


def storm_model(path: Path):  # noqa: ANN201
    import stormpy

    options = stormpy.io.DirectEncodingParserOptions()
    options.build_choice_labeling = True
    return stormpy.build_model_from_drn[stormpy.Interval](str(path), options=options)


def storm_values(model, prop: str, mode: str) -> np.ndarray:  # noqa: ANN001
    import stormpy

    from dkl2prism.synthesis.storm import storm_environment

    result = stormpy.model_checking(model, stormpy.parse_properties(prop)[0], environment=storm_environment(1e-14),
                                    uncertainty_resolution_mode=getattr(stormpy.UncertaintyResolutionMode, mode))
    return np.asarray(result.get_value_vector(), dtype=np.float64)


def csv_of(directory: Path) -> dict[str, np.ndarray]:
    return read_strategy_csv(directory / "strategy.csv", ("a1", "a2", "a3", "a4"))


# ---------------------------------------------------------------------------------------------------
# Files written and read back


def test_every_file_is_written_and_reads_back(run_dir: Path, exported: Path) -> None:
    for name in PRODUCT_FILES + INDUCED_FILES + STRATEGY_FILES + ("imdp.drn", "imdp.tra"):
        assert (exported / name).is_file(), name
    bundle = load_bundle(run_dir)
    p = bundle.product
    back = read_drn(exported / "product.drn")  # our reader: bit-identical intervals, the run's action order
    assert back.action_names == p.action_names
    for name in ("row_group", "row_action", "row_ptr", "col", "lo", "hi"):
        assert np.array_equal(getattr(back, name), getattr(p, name)), name
    assert back.labels[back.propositions.index("fail")].tolist() == [1, 2]

    # PRISM's .tra of the product, parsed here: the same entries in the same order
    tra = (exported / "product.tra").read_text().splitlines()
    assert tra[0] == f"{p.n_states} {p.n_rows} {p.n_transitions}"
    lo = np.array([float(ln.split("[")[1].split(",")[0]) for ln in tra[1:]])
    assert np.array_equal(lo, p.lo)
    sta = (exported / "product.sta").read_text().splitlines()
    assert sta[0] == "(sink,cell,dfa)" and sta[1] == "0:(1,-1,-1)" and len(sta) == p.n_states + 1
    idtmc = (exported / "induced.tra").read_text().splitlines()
    assert len(idtmc[0].split()) == 2 and re.fullmatch(r"\d+ \d+ \[[^,\]]+,[^\]]+\]", idtmc[1])

    # strategy.csv: controller.npz's bounds, bit for bit, at every pair
    csv = csv_of(exported)
    tables = StrategyTables.load(run_dir / "controller.npz")
    pairs = csv["cell"] >= 0
    assert np.array_equal(csv["p_lo"][pairs], tables.p_lo[csv["cell"][pairs], csv["dfa_state"][pairs]])
    assert np.array_equal(csv["p_hi"][pairs], tables.p_hi[csv["cell"][pairs], csv["dfa_state"][pairs]])
    assert np.array_equal(csv["action"][pairs], tables.strategy[csv["cell"][pairs], csv["dfa_state"][pairs]])
    assert csv["p_lo"][:4].tolist() == [1, 0, 0, 0] and csv["p_hi"][:4].tolist() == [1, 0, 0, 1]
    assert np.array_equal(np.flatnonzero(csv["initial"]), np.unique(p.initial_state_of_cell))

    # Storm reads both DRN files: the product as an interval MDP, the induced model as an interval DTMC
    product = storm_model(exported / "product.drn")
    induced = storm_model(exported / "induced.drn")
    assert (product.nr_states, product.nr_choices, product.nr_transitions) == (p.n_states, p.n_rows, p.n_transitions)
    assert str(induced.model_type) == "ModelType.DTMC" and induced.supports_uncertainty
    assert induced.nr_choices == p.n_states
    assert sorted(product.initial_states) == np.unique(p.initial_state_of_cell).tolist()


def test_scheduler_file_is_storms_own_text(exported: Path) -> None:
    import stormpy.developer.storage as st

    from dkl2prism.synthesis.storm import check_reachability

    model = storm_model(exported / "product.drn")
    _, scheduler = check_reachability(model, "accept", "ROBUST", 1e-6)
    choice = st.SchedulerChoice.instantiations[(float,)]
    for s, c in enumerate(csv_of(exported)["choice"].tolist()):  # tiny model: a loop is fine in a test
        scheduler.set_choice(choice(c), s)
    assert (exported / "strategy.sched").read_text() == scheduler.to_str()


# ---------------------------------------------------------------------------------------------------
# Values: Storm and PRISM reproduce p̌ and p̂


def test_storm_reproduces_p_lo_and_p_hi_on_the_induced_model(exported: Path) -> None:
    csv = csv_of(exported)
    init = np.flatnonzero(csv["initial"])
    induced = storm_model(exported / "induced.drn")
    p_lo = storm_values(induced, 'Pmin=? [F "accept"]', "MINIMIZE")
    p_hi = 1.0 - storm_values(induced, 'Pmin=? [F "fail"]', "MINIMIZE")
    assert np.max(np.abs(p_lo - csv["p_lo"])[init]) <= AGREE
    assert np.max(np.abs(p_hi - csv["p_hi"])[init]) <= AGREE
    # soundness direction, up to the value iteration's own stopping error
    assert np.all(p_lo[init] >= csv["p_lo"][init] - AGREE) and np.all(p_hi[init] <= csv["p_hi"][init] + AGREE)


def prism_per_initial_state(directory: Path, model: str, tmp_path: Path) -> list[dict[int, float]]:
    """Every property of ``model``.props, answered by PRISM at each initial state: one JVM per model file,
    the exported properties wrapped in ``filter(printall, ..., "init")`` (PRISM's per-state listing)."""
    lines = [ln.strip().rstrip(";") for ln in (directory / f"{model}.props").read_text().splitlines()]
    props = [ln for ln in lines if ln and not ln.startswith("//")]
    tmp_path.mkdir(parents=True, exist_ok=True)
    wrapped = tmp_path / f"{model}.filtered.props"
    wrapped.write_text("".join(f'filter(printall, {q}, "init");\n' for q in props))
    out = run_prism(["-importmodel", f"{model}.tra,lab,sta", str(wrapped), *PRISM_TIGHT], timeout=120, cwd=directory)
    blocks = re.findall(r'Results \(including zeros\) for filter "init":\n((?:\d+:\([^)]*\)=\S+\n)+)', out)
    assert len(blocks) == len(props), out[-3000:]
    return [{int(m[0]): float(m[1]) for m in re.findall(r"^(\d+):\([^)]*\)=(\S+)$", b, re.M)} for b in blocks]


def test_prism_reproduces_the_bounds_and_agrees_with_storm(exported: Path, tmp_path: Path) -> None:
    require_prism()
    csv = csv_of(exported)
    init = np.flatnonzero(csv["initial"])
    p_lo, p_hi = (np.array([v[s] for s in init.tolist()])
                  for v in prism_per_initial_state(exported, "induced", tmp_path))
    assert np.max(np.abs(p_lo - csv["p_lo"][init])) <= AGREE
    assert np.max(np.abs(p_hi - csv["p_hi"][init])) <= AGREE
    robust, maxmax = (np.array([v[s] for s in init.tolist()])
                      for v in prism_per_initial_state(exported, "product", tmp_path))
    storm_maxmax = storm_values(storm_model(exported / "product.drn"), 'Pmax=? [F "accept"]', "MAXIMIZE")
    assert np.max(np.abs(maxmax - storm_maxmax[init])) <= AGREE
    assert np.all(robust >= csv["p_lo"][init] - AGREE)  # the robust optimum is ≥ the strategy's p̌


# ---------------------------------------------------------------------------------------------------
# --pad-choices


def test_pad_choices_equal_counts_same_values(exported: Path, padded: Path) -> None:
    model = storm_model(padded / "product.drn")
    plain = storm_model(exported / "product.drn")
    matrix = model.transition_matrix
    counts = {matrix.get_row_group_end(s) - matrix.get_row_group_start(s) for s in range(model.nr_states)}
    assert counts == {4} and model.nr_states == plain.nr_states  # the sinks' 1 and the cells' 4 choices
    for mode in ("ROBUST", "MAXIMIZE"):
        assert np.array_equal(storm_values(model, 'Pmax=? [F "accept"]', mode),
                              storm_values(plain, 'Pmax=? [F "accept"]', mode)), mode
    for name in INDUCED_FILES + STRATEGY_FILES:  # choice indices of the original rows are unchanged
        assert (padded / name).read_bytes() == (exported / name).read_bytes(), name
    tra = (padded / "product.tra").read_text().splitlines()
    assert tra[0].split()[1] == str(4 * model.nr_states)
    assert "//# product-padded 1" in (padded / "product.drn").read_text()[:2000]


@pytest.mark.slow
def test_prism_reads_the_padded_product_with_the_same_values(exported: Path, padded: Path, tmp_path: Path) -> None:
    require_prism()
    plain = prism_per_initial_state(exported, "product", tmp_path / "plain")
    pad = prism_per_initial_state(padded, "product", tmp_path / "pad")
    for a, b in zip(plain, pad):
        assert a.keys() == b.keys() and max(abs(a[s] - b[s]) for s in a) <= 1e-12


def test_format_drn_and_prism_split_the_files(run_dir: Path, tmp_path: Path) -> None:
    assert main(["--quiet", "export", str(run_dir), "--format", "drn", "--to", str(tmp_path / "drn")]) == 0
    assert main(["--quiet", "export", str(run_dir), "--format", "prism", "--to", str(tmp_path / "prism")]) == 0
    drn, prism = set(files_under(tmp_path / "drn")), set(files_under(tmp_path / "prism"))
    assert {"imdp.drn", "product.drn", "induced.drn", *STRATEGY_FILES} == drn
    assert {"product.tra", "induced.tra", "product.props", "induced.props", *STRATEGY_FILES} <= prism
    assert not any(f.endswith(".drn") for f in prism)


# ---------------------------------------------------------------------------------------------------
# `dkl2prism check` on the exported product


def test_check_reads_the_product_back(capsys: pytest.CaptureFixture[str], exported: Path, padded: Path,
                                      tmp_path: Path) -> None:
    import json

    rc, out, err = cli(capsys, "check", exported / "product.drn", "--json", tmp_path / "c.json")
    assert rc == 0, err
    assert "pass the certificate check" in out and "WARNING" not in out
    record = json.loads((tmp_path / "c.json").read_text())
    csv = csv_of(exported)
    init = np.flatnonzero(csv["initial"])
    assert record["state"] == init.tolist() and record["certified"] is True
    assert record["p_lo"] == csv["p_lo"][init].tolist() and record["p_hi"] == csv["p_hi"][init].tolist()
    assert np.max(np.abs(np.array(record["p_lo_estimate"]) - csv["p_lo"][init])) <= AGREE
    assert np.max(np.abs(np.array(record["p_hi_estimate"]) - csv["p_hi"][init])) <= AGREE
    rc, out, err = cli(capsys, "check", padded / "product.drn")
    assert rc == 0 and "pass the certificate check" in out, err


def test_check_rejects_a_strategy_csv_that_claims_too_much(capsys: pytest.CaptureFixture[str], exported: Path,
                                                           tmp_path: Path) -> None:
    dest = tmp_path / "exp"
    shutil.copytree(exported, dest)
    csv = csv_of(dest)
    s = int(np.flatnonzero((csv["cell"] >= 0) & (csv["p_lo"] > 0.01) & (csv["p_lo"] < 0.99))[0])
    lines = (dest / "strategy.csv").read_text().splitlines(keepends=True)
    row = next(i for i, ln in enumerate(lines) if ln.startswith(f"{s},"))
    fields = lines[row].rstrip("\n").split(",")
    fields[6] = repr(float(fields[6]) + 1e-6)  # a p_lo above the strategy's true value
    lines[row] = ",".join(fields) + "\n"
    (dest / "strategy.csv").write_text("".join(lines))
    rc, _, err = cli(capsys, "check", dest / "product.drn")
    assert rc == EXIT_BAD_INPUT and f"at state {s} do not pass the certificate check" in err, err
    assert "Traceback" not in err
    rc, _, err = cli(capsys, "check", dest / "induced.drn")
    assert rc == EXIT_BAD_INPUT and "not the product" in err
    rc, _, err = cli(capsys, "check", dest / "imdp.drn")
    assert rc == EXIT_BAD_INPUT and "--formula" in err


def test_one_minus_down_is_below_the_exact_difference() -> None:
    from fractions import Fraction

    x = np.array([0.0, 1e-300, 0.1, 0.3, 1 / 3, 0.5, 0.7, 1.0, 2.0**-60])
    d = one_minus_down(x)
    assert all(Fraction(float(a)) <= 1 - Fraction(float(b)) for a, b in zip(d, x))
    assert d[5] == 0.5 and d[7] == 0.0 and d[0] == 1.0  # exact where 1 - x is a double


# ---------------------------------------------------------------------------------------------------
# Bad input: one clear line, nothing written


def test_export_without_controller(capsys: pytest.CaptureFixture[str], run_dir: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    (run / "controller.npz").unlink()
    before = files_under(run)
    rc, _, err = cli(capsys, "export", run, "--format", "all")
    assert rc == EXIT_BAD_INPUT and "no controller.npz" in err and "Traceback" not in err, err
    rc, _, err = cli(capsys, "export", run, "--format", "prism", "--to", tmp_path / "out")
    assert rc == EXIT_BAD_INPUT and "no controller.npz" in err, err
    assert files_under(run) == before and not (tmp_path / "out").exists()
    rc, _, err = cli(capsys, "export", run, "--format", "imdp", "--to", tmp_path / "imdp")  # the IMDP alone still works
    assert rc == 0, err
    written = set(files_under(tmp_path / "imdp"))
    assert {"imdp.drn", "imdp.lab", "imdp.sta", "imdp.tra"} <= written and not any("product" in f for f in written)


def test_export_with_a_mismatching_formula(capsys: pytest.CaptureFixture[str], run_dir: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    task = run / "task.toml"
    text = task.read_text()
    assert 'formula = "G(!b) & F(a)"' in text
    task.write_text(text.replace('formula = "G(!b) & F(a)"', 'formula = "F(a)"'))
    before = files_under(run)
    rc, _, err = cli(capsys, "export", run, "--format", "all")
    assert rc == EXIT_BAD_INPUT and "another formula" in err and "'F(a)'" in err and "Traceback" not in err, err
    assert files_under(run) == before


def test_export_refuses_bounds_that_do_not_hold(capsys: pytest.CaptureFixture[str], run_dir: Path,
                                                tmp_path: Path) -> None:
    from dataclasses import replace

    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    tables = StrategyTables.load(run / "controller.npz")
    p_lo = tables.p_lo.copy()
    cell, dfa = np.argwhere((p_lo > 0.01) & (p_lo < 0.99))[0]
    p_lo[cell, dfa] += 1e-6  # claims more than the strategy guarantees
    replace(tables, p_lo=p_lo).save(run / "controller.npz")
    before = files_under(run)
    rc, _, err = cli(capsys, "export", run, "--format", "all")
    assert rc == EXIT_BAD_INPUT and f"(cell {cell}, DFA state {dfa}) do not pass the certificate check" in err, err
    assert files_under(run) == before
