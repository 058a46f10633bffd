"""The paper's comparison: methods and parameter sweeps ranked by TOPSIS (2.2, 2.3).

Both epochs are read once; every variant then works from the same points
and ``uni`` rasters through the same node-square medians. The U-Net runs its
network once and is re-thresholded for each ``ulim``. Ground-filter variants
run in parallel processes. Every variant, "w/o filtering" included, enters
the TOPSIS normalisation; the table reports the best variant of each method,
as the paper's Tables 2 and 3 do.
"""

from __future__ import annotations

import logging
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from core import evaluation, pipeline
from core.config import FILTER_METHODS, PipelineConfig
from core.correction import unet_step
from core.displacement import Displacement, rethreshold
from core.errors import ParameterError
from core.inference import load_model
from core.progress import CancelCheck, Progress, ProgressCallback

log = logging.getLogger(__name__)

#: The paper's sweeps (2.2; Tables 2 and 3).
ULIMS = (0.15, 0.20, 0.25)
SMRF_SLOPES = (0.001, 0.005, 0.01, 0.03, 0.05, 0.10, 0.15)
CSF_RIGIDNESS = (1, 2, 3)
ATIN_ANGLES = (10.0, 15.0, 25.0, 35.0)
ATIN_DISTANCES = (0.05, 0.15, 0.20)
METHOD_NAMES = {"none": "w/o filtering", "unet": "U-Net", "smrf": "SMRF", "csf": "CSF",
                "atin": "ATIN"}


@dataclass(frozen=True)
class VariantSpec:
    """One method with one parameter set.

    Attributes
    ----------
    method : str
    label : str
        Method and parameters as in the paper's tables, e.g. ``SMRF, st = 0.01``.
    params : object
        Filter parameters (``None`` for ``none``); the ``ulim`` for ``unet``.
    postfilter : bool
        Whether the IQR post-filter is applied on top.
    """

    method: str
    label: str
    params: object = None
    postfilter: bool = False


def default_variants(methods=("none", "unet", "smrf", "csf", "atin"),
                     postfilter: bool = False) -> list[VariantSpec]:
    """The paper's parameter sweeps for ``methods``; with ``postfilter`` each also with IQR."""
    from core.ground_filters import FILTERS

    out = []
    for method in methods:
        if method == "none":
            out.append(VariantSpec("none", METHOD_NAMES["none"]))
        elif method == "unet":
            out += [VariantSpec("unet", f"U-Net, ulim = {round(u * 100)} cm", u) for u in ULIMS]
        elif method == "smrf":
            cls = FILTERS["smrf"].params
            out += [VariantSpec("smrf", f"SMRF, st = {s:g}", replace(cls(), slope=s))
                    for s in SMRF_SLOPES]
        elif method == "csf":
            cls = FILTERS["csf"].params
            out += [VariantSpec("csf", f"CSF, rig = {r}", replace(cls(), rigidness=r))
                    for r in CSF_RIGIDNESS]
        elif method == "atin":
            cls = FILTERS["atin"].params
            out += [VariantSpec("atin", f"ATIN, ma = {a:g} deg, md = {round(d * 100)} cm",
                                replace(cls(), max_angle_deg=a, max_distance=d))
                    for a in ATIN_ANGLES for d in ATIN_DISTANCES]
        else:
            raise ParameterError(
                f"unknown method {method!r}; expected some of {', '.join(METHOD_NAMES)}")
    if postfilter:
        out += [replace(v, label=f"{v.label} + IQR", postfilter=True) for v in out]
    return out


@dataclass(frozen=True)
class Comparison:
    """Outcome of :func:`compare`.

    Attributes
    ----------
    results : dict
        Label → :class:`~core.displacement.Displacement` of every variant.
    evaluations : dict
        Label → :class:`~core.evaluation.Evaluation`.
    ranked : list of Variant
        Every variant, best first.
    best : list of Variant
        The best variant of each method, best first (the paper's table).
    crs : pyproj.CRS or None
    record : dict
    """

    results: dict
    evaluations: dict
    ranked: list
    best: list
    crs: object
    record: dict = field(repr=False)


def _filter_job(method: str, params, x, y, z):
    """Ground mask of one epoch (run in a worker process)."""
    _, ground_fn = pipeline.filter_parts(method, params)
    return ground_fn(x, y, z, params)


def compare(epoch1, epoch2, region, reference: str, variants: list[VariantSpec],
            config: PipelineConfig | None = None, *, model=None, crs=None, region_crs=None,
            workers: int = 1, postfilter_params=None, progress: ProgressCallback | None = None,
            cancelled: CancelCheck | None = None) -> Comparison:
    """Run every variant on one epoch pair and rank them against ``reference``.

    Parameters
    ----------
    epoch1, epoch2, region
        As for :func:`core.pipeline.run`.
    reference : str
        ``"zero"``, a CSV of node displacements or a raster (see
        :func:`core.evaluation.load_reference`).
    variants : list of VariantSpec
        Usually :func:`default_variants`; must include ``none`` (the paper
        normalises with it).
    config : PipelineConfig, optional
    model : path, optional
        U-Net checkpoint.
    workers : int
        Processes for the ground-filter variants.
    postfilter_params : IQRParams, optional
    progress, cancelled : callable, optional
    """
    from core.postfilter import postfilter_displacement

    config = config or PipelineConfig()
    if not any(v.method == "none" for v in variants):
        raise ParameterError("the comparison needs the 'none' (w/o filtering) variant: the "
                             "paper's TOPSIS normalisation includes it")
    labels = [v.label for v in variants]
    if len(set(labels)) != len(labels):
        twice = sorted({x for x in labels if labels.count(x) > 1})
        raise ParameterError(f"variant labels must differ; repeated: {', '.join(twice)}")
    prog = Progress.of(progress, cancelled)
    timer = pipeline.Timer()
    methods = {v.method for v in variants}
    contexts = [pipeline.filter_margin(config, v.params) for v in variants
                if v.method in FILTER_METHODS]
    checked = pipeline.check_inputs(epoch1, epoch2, region, replace(config, method="none"),
                                    crs=crs, region_crs=region_crs,
                                    margin=max(contexts, default=config.margin))
    loaded = device = None
    if "unet" in methods:
        loaded, device = load_model(model, config)
    nodes = checked.nodes
    ref = evaluation.load_reference(reference, nodes, checked.epochs.crs)
    prep = pipeline.prepare(checked, config, collect="all", progress=prog.sub(0.0, 0.3),
                            timer=timer)
    results: dict[str, Displacement] = {}
    all_points = [prep.square_points(x, y, z) for x, y, z in prep.points]
    for v in variants:
        if v.method == "none" and not v.postfilter:
            results[v.label] = pipeline.baseline_displacement(prep.nodes, *prep.cells,
                                                              *all_points, config)
    if "unet" in methods:
        first = next(v for v in variants if v.method == "unet")
        unet = unet_step(prep, replace(config, method="unet", ulim=first.params),
                                  loaded, device, prog.sub(0.3, 0.5), timer)
        for v in variants:
            if v.method == "unet" and not v.postfilter:
                results[v.label] = rethreshold(unet, v.params)

    jobs = [(v, i) for v in variants if v.method in FILTER_METHODS and not v.postfilter
            for i in (0, 1)]
    masks: dict[tuple[str, int], np.ndarray] = {}
    done_share = prog.sub(0.5, 0.95)
    if jobs:
        if workers > 1:
            pool = ProcessPoolExecutor(max_workers=workers)
            futures = {pool.submit(_filter_job, v.method, v.params, *prep.points[i]): (v, i)
                       for v, i in jobs}
            pending = set(futures)
            try:
                while pending:
                    finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                    for f in finished:
                        v, i = futures[f]
                        masks[v.label, i] = f.result()
                    # Also a cancel point while the filters run.
                    done_share.step(len(masks) / len(jobs),
                                    f"ground filters: {len(masks)} of {len(jobs)} runs")
            finally:
                # On cancel or error, queued runs are dropped instead of awaited.
                pool.shutdown(wait=not pending, cancel_futures=True)
        else:
            for v, i in jobs:
                masks[v.label, i] = _filter_job(v.method, v.params, *prep.points[i])
                done_share.step(len(masks) / len(jobs),
                                f"ground filters: {len(masks)} of {len(jobs)} runs ({v.label})")
        for v in variants:
            if v.method in FILTER_METHODS and not v.postfilter:
                pts = [prep.square_points(*prep.points[i], masks[v.label, i]) for i in (0, 1)]
                results[v.label] = pipeline.baseline_displacement(prep.nodes, *prep.cells, *pts,
                                                                  config, v.method)
    for v in variants:
        if v.postfilter:
            base = results[v.label.removesuffix(" + IQR")]
            results[v.label] = postfilter_displacement(base, postfilter_params)

    evaluations = {v.label: evaluation.evaluate(results[v.label], ref, label=v.label)
                   for v in variants}
    ranked = evaluation.rank_variants([evaluation.Variant(v.label, evaluations[v.label].metrics)
                                       for v in variants])
    method_of = {v.label: v.method + (" + IQR" if v.postfilter else "") for v in variants}
    best, seen = [], set()
    for row in ranked:
        if method_of[row.label] not in seen:
            seen.add(method_of[row.label])
            best.append(row)
    prog.step(1.0, "Comparison done")
    record = {"reference": ref.to_dict(), "variants": labels,
              "timings_s": timer.seconds, "nodes": len(prep.nodes),
              "parameters": config.to_dict(), "versions": pipeline.versions()}
    return Comparison(results, evaluations, ranked, best, prep.epochs.crs, record)


def write_comparison(out_dir: Path, comp: Comparison, overwrite: bool = False) -> list[Path]:
    """Write the paper-style tables, every variant's metrics, maps and an HTML page."""
    from core import figures
    from core.export import write_atomically, write_record

    out_dir = Path(out_dir)
    best_labels = [v.label for v in comp.best]
    maps = {label: f"map_{k + 1}.png" for k, label in enumerate(best_labels)}

    def html(path: Path) -> None:
        from html import escape

        rows = "".join("<tr>" + "".join(f"<td>{escape(c)}</td>" for c in r) + "</tr>"
                       for r in evaluation.table_rows(comp.best))
        cells = "".join(f'<figure><img src="{maps[label]}" alt="{escape(label)}"><figcaption>'
                        f"{escape(label)}</figcaption></figure>" for label in best_labels)
        head = "".join(f"<th>{escape(h)}</th>" for h in evaluation.TABLE_HEADER)
        path.write_text(
            "<!DOCTYPE html><html><head><meta charset='utf-8'><title>Comparison</title>"
            "<style>body{font-family:sans-serif}table{border-collapse:collapse}"
            "td,th{border:1px solid #999;padding:4px 8px}figure{display:inline-block;"
            "margin:4px}img{width:420px}</style></head><body><h1>Vertical displacement: "
            f"comparison of methods</h1><table><tr>{head}</tr>{rows}</table>{cells}"
            "</body></html>\n", encoding="utf-8")

    writers = {
        "table.md": lambda p: evaluation.write_table_markdown(p, comp.best),
        "table.csv": lambda p: evaluation.write_table_csv(p, comp.best),
        "variants.csv": lambda p: evaluation.write_table_csv(p, comp.ranked),
        "comparison.json": lambda p: write_record(p, {
            **comp.record, "ranked": [{"label": v.label, "tindex": v.tindex,
                                       "metrics": v.metrics.to_dict()} for v in comp.ranked]}),
        "comparison.html": html,
    }
    for label, name in maps.items():
        ev = comp.evaluations[label]
        writers[name] = lambda p, ev=ev: figures.class_map(
            p, ev.nodes.x, ev.nodes.y, ev.classes, ev.config.class_edges, ev.label,
            evaluation.CLASS_UNDETERMINED)
    return write_atomically(out_dir, writers, overwrite)
