"""Verdicts on the paper's claimed orderings and on the probes' gains (computed here; smv2d.report formats them)."""

from __future__ import annotations

import math
import statistics
from typing import TYPE_CHECKING, Any, Mapping

import pandas as pd

from smv2d.report.ablation import VERDICT_NOISE_FACTOR, measured_value, noise_row_name

if TYPE_CHECKING:
    from smv2d.ablation.runner import PlannedRow
    from smv2d.ablation.spec import AblationSpec, Claim, ProbeSpec


def seed_noise(rows: list[PlannedRow], results: Mapping[str, Mapping | None], metrics) -> dict[str, float]:
    """The sample standard deviation of each metric over the seeds of the row that measures the noise (the base
    row unless the spec names another; at least two seeds): the +- the report prints and the noise its verdicts
    compare differences with."""
    base = [r for r in rows if r.row.measures_noise]
    values = {m: [measured_value(results.get(r.key), m) for r in base] for m in metrics}
    return {m: statistics.stdev(v) for m, v in values.items() if len(v) > 1 and not any(math.isnan(x) for x in v)}


def verdict(claim: Claim, values: Mapping[str, float], noise: float | None) -> dict[str, Any]:
    """reproduced / reversed / undecided for one claimed ordering, from the two rows' measured values and the seed
    noise (standard deviation) of its metric: decided only where |difference| >= 2 x noise."""
    a, b = values.get(claim.better, float("nan")), values.get(claim.worse, float("nan"))
    margin = (a - b) if claim.op in (">", ">=") else (b - a)  # > 0: the claimed direction
    if math.isnan(margin):
        outcome = "not measured"
    elif noise is None or math.isnan(noise):
        outcome = "undecided (no seed noise measured)"
    elif abs(margin) < VERDICT_NOISE_FACTOR * noise or margin == 0:
        outcome = "undecided"
    else:
        outcome = "reproduced" if margin > 0 else "reversed"
    return {
        "claim": str(claim),
        "metric": claim.metric,
        "a": a,
        "b": b,
        "difference": a - b,
        "noise": noise,
        "verdict": outcome,
    }


def verdicts(
    spec: AblationSpec, rows: list[PlannedRow], results: Mapping[str, Mapping | None], noise: Mapping[str, float]
) -> list[dict[str, Any]]:
    """One verdict per claim of the spec, from the rows' measured values and the seed noise. A row's value is its
    run's (seed 0, as in the table); the noise row's is the mean of its seeds where several were trained (one
    seed's luck would otherwise decide every claim that involves it)."""
    out = []
    for claim in spec.claims:
        values = {r.row.label: measured_value(results.get(r.key), claim.metric) for r in rows if not r.is_noise}
        seeds = [measured_value(results.get(r.key), claim.metric) for r in rows if r.row.measures_noise]
        seeds = [v for v in seeds if not math.isnan(v)]
        base = next((r.row.label for r in rows if r.row.measures_noise and not r.is_noise), None)
        if base is not None and len(seeds) > 1:
            values[base] = statistics.fmean(seeds)
        spread = noise.get(claim.metric)
        found = verdict(claim, values, None if spread == 0 else spread)
        if spread == 0 and found["verdict"] != "not measured":  # e.g. every seed at mAP 0: a floor, not a noise
            found["verdict"] = f"undecided (the {noise_row_name(rows)}'s seeds are identical: no noise measured)"
        found["base_seeds"] = len(seeds) if base in (claim.better, claim.worse) and len(seeds) > 1 else 1
        found["noise_row"] = base
        out.append(found)
    return out


def gain_verdicts(spec: ProbeSpec, frame: pd.DataFrame, noise: Mapping[str, float]) -> list[str]:
    """One line per knob value and gain: above / below zero, or within the noise (a gain is a difference of two
    runs: its noise is sqrt(2) x the seed std, decided at VERDICT_NOISE_FACTOR times that); and per gain the trend
    from the knob's first value to its last (a difference of two gains: 2 x the seed std)."""

    def decided(x: float, bar: float, up: str, down: str) -> str:
        return "within the noise" if math.isnan(x) or abs(x) < bar else (up if x > 0 else down)

    knob = spec.knob.split(".")[-1]
    lines = []
    for m in spec.metrics:
        std = noise.get(m)
        for a, b in spec.gains:
            column = f"{m} gain {a} - {b}"
            if std is None:
                lines.append(f"- {m}, {a} - {b}: no seed noise measured, no verdict")
                continue
            bar = VERDICT_NOISE_FACTOR * math.sqrt(2) * std
            for value, gain in zip(frame[knob], frame[column]):
                lines.append(
                    f"- {m}, {a} - {b} at {knob} = {value}: **{decided(gain, bar, 'positive', 'negative')}** "
                    f"({gain:+.2f}, twice its noise {bar:.2f})"
                )
            first, last = frame[column].iloc[0], frame[column].iloc[-1]
            bar = VERDICT_NOISE_FACTOR * 2 * std
            lines.append(
                f"- {m}, {a} - {b} from {knob} = {frame[knob].iloc[0]} to {frame[knob].iloc[-1]}: "
                f"**{decided(last - first, bar, 'rises', 'falls')}** ({first:+.2f} -> {last:+.2f}, change "
                f"{last - first:+.2f}, twice its noise {bar:.2f})"
            )
    return lines
