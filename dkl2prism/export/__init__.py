"""Files with which a Storm or PRISM user reproduces a run's strategy and its certified bounds p̌, p̂.

``dkl2prism export RUN --format all`` writes, next to the IMDP (imdp.drn, imdp.tra/.lab/.sta):

- ``product.drn``, ``product.tra/.lab/.sta``: the product IMDP × DFA exactly as synthesised (models.py);
- ``product.props``, ``induced.props``: PRISM properties whose answers are the robust optimum, p̌ and p̂
  (props.py);
- ``strategy.csv``: per product state its pair, the strategy's action and choice index, p̌ and p̂;
  ``strategy.sched``: the choices in Storm's scheduler text format (strategy.py);
- ``induced.drn``, ``induced.tra/.lab/.sta``: the product with the strategy applied, an interval DTMC on
  which ``Pmin=? [F "accept"]`` is p̌'s exact value and 1 − ``Pmin=? [F "fail"]`` p̂'s (models.py).

``--format drn`` writes only the DRN files (imdp.drn, product.drn, induced.drn) and the strategy files,
``--format prism`` only the PRISM ones (.tra/.lab/.sta of all three models, the properties) and the
strategy files; ``--format imdp`` the IMDP alone (what ``drn``/``prism`` wrote before the product export).
``--pad-choices`` gives every state of product.drn/.tra the same number of choices (readers such as
IntervalMDP.jl's need it; values unchanged, see models.py). Everything is checked before the first file is
written (bundle.py), and every file is written atomically, so a failed export leaves no partial file.
"""

from __future__ import annotations

from pathlib import Path

from dkl2prism.export.bundle import ProductBundle, load_bundle

__all__ = ["ProductBundle", "export_product", "load_bundle"]


def export_product(bundle: ProductBundle, dest: Path, drn: bool = True, prism: bool = True,
                   pad_choices: bool = False) -> list[Path]:
    """Write the product, strategy and property files of ``bundle`` (:func:`load_bundle` of a run directory)
    into ``dest`` (module docstring); returns the paths written."""
    from dkl2prism.export.models import induced_model, product_model, write_drn, write_prism
    from dkl2prism.export.props import write_props
    from dkl2prism.export.strategy import write_storm_scheduler, write_strategy_csv

    product = product_model(bundle, pad=pad_choices)
    induced = induced_model(bundle)
    dest.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    if drn:
        written.append(write_drn(bundle, product, dest / "product.drn", "product", padded=pad_choices))
        written.append(write_drn(bundle, induced, dest / "induced.drn", "induced"))
    if prism:
        written += write_prism(bundle, product, dest / "product", "product")
        written += write_prism(bundle, induced, dest / "induced", "induced")
        written += write_props(dest)
    written.append(write_strategy_csv(bundle, dest / "strategy.csv"))
    written.append(write_storm_scheduler(bundle, dest / "strategy.sched"))
    return written
