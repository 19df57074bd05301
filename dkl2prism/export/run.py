"""``dkl2prism export``: a finished run's IMDP, product, strategy and properties in the formats of Storm
(DRN) and PRISM (explicit files), into the run directory or another folder."""

from __future__ import annotations

import contextlib
from pathlib import Path

from dkl2prism.errors import Dkl2PrismError, RunDirError


def export_run(run_dir: Path, fmt: str, to: Path | None, pad_choices: bool = False) -> list[Path]:
    """Re-export a finished run's IMDP (from its DRN, which is complete) and, unless ``fmt`` is "imdp", its
    product, strategy and properties (:mod:`dkl2prism.export`): "drn" the DRN files, "prism" the PRISM
    files, "all" both. The product is checked before anything is written."""
    from dkl2prism.export import export_product, load_bundle
    from dkl2prism.imdp.drn import read_drn, write_drn
    from dkl2prism.imdp.prism import write_prism
    from dkl2prism.io.rundir import RunDir, run_dir_lock

    if fmt not in ("drn", "prism", "all", "imdp"):
        raise Dkl2PrismError(f"unknown export format {fmt!r}; choose drn, prism, all or imdp")
    RunDir.open(run_dir)
    src = run_dir / "imdp.drn"
    if not src.is_file():
        raise RunDirError(f"{run_dir} has no imdp.drn; re-run the task")
    dest = to or run_dir
    into_run = dest.resolve() == run_dir.resolve()
    # writing into the run directory: not while a run writes it
    with run_dir_lock(run_dir) if into_run else contextlib.nullcontext():
        imdp = read_drn(src)
        # the product is built and checked first: a missing or mismatching controller fails before any file
        # is written
        bundle = load_bundle(run_dir) if fmt != "imdp" else None
        dest.mkdir(parents=True, exist_ok=True)
        written = []
        if fmt in ("drn", "all", "imdp"):
            if not into_run:
                write_drn(imdp, dest / "imdp.drn")
            written.append(dest / "imdp.drn")
        if fmt in ("prism", "all", "imdp"):
            written += list(write_prism(imdp, dest / "imdp"))
        if bundle is not None:
            written += export_product(bundle, dest, drn=fmt in ("drn", "all"), prism=fmt in ("prism", "all"),
                                      pad_choices=pad_choices)
        return written
