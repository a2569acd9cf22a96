"""Verdicts on the paper's claimed orderings and on the probes' gains (computed here; smv2d.report formats them)."""

from __future__ import annotations

import math
import statistics
from typing import TYPE_CHECKING, Any, Mapping

import pandas as pd
from scipy import stats

from smv2d.report.ablation import VERDICT_NOISE_FACTOR, measured_value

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


ALPHA = 0.05
"""The family-wise error rate of an invocation's verdicts: Holm's correction over all the claims it decides."""

MARGINS = {"mAP": 0.5, "NDS": 0.5}
"""Equivalence margins in the tables' units (points of percent) where a spec's ``margins`` name none: a difference
whose confidence interval lies within +-margin is a decision too ("equivalent", TOST)."""

MAX_SEEDS = 50
"""How far ``seeds_needed`` looks."""


def holds(claim: Claim, a: float, b: float) -> bool:
    """Whether values a (the claim's first row) and b (its second) are in the claimed order."""
    return {">": a > b, ">=": a >= b, "<": a < b, "<=": a <= b}[claim.op]


def paired_values(claim: Claim, rows: list[PlannedRow], results: Mapping[str, Mapping | None]):
    """The two rows' measured values on the seeds both were trained with (rows share the warm start, so seed s of
    one row is paired with seed s of the other): (seeds, a values, b values)."""

    def by_seed(label: str) -> dict[int, float]:
        values = {r.seed: measured_value(results.get(r.key), claim.metric) for r in rows if r.row.label == label}
        return {s: v for s, v in values.items() if not math.isnan(v)}

    a, b = by_seed(claim.better), by_seed(claim.worse)
    seeds = sorted(set(a) & set(b))
    return seeds, [a[s] for s in seeds], [b[s] for s in seeds]


def paired_test(a: list[float], b: list[float], margin: float | None, alpha: float = ALPHA) -> dict[str, Any]:
    """Paired t-test of mean(a - b) = 0 (two-sided, scipy's one-sample t-test on the differences) and, with a
    margin, TOST of |mean(a - b)| >= margin; the (1 - alpha) confidence interval of the mean difference. Raw
    p-values (the family's correction comes later)."""
    d = [x - y for x, y in zip(a, b)]
    n = len(d)
    out: dict[str, Any] = {"seeds": n, "a": statistics.fmean(a) if n else float("nan")}
    out["b"] = statistics.fmean(b) if n else float("nan")
    out["difference"] = statistics.fmean(d) if n else float("nan")
    out.update(sd=float("nan"), ci=(float("nan"), float("nan")), p_difference=None, p_equivalence=None)
    if n < 2:
        return out
    mean, sd = out["difference"], statistics.stdev(d)
    out["sd"] = sd
    if sd == 0:  # every seed pair differs by the same amount: no spread to test against (scipy gives nan)
        out["ci"] = (mean, mean)
        out["p_difference"] = 0.0 if mean != 0 else 1.0
        if margin is not None:
            out["p_equivalence"] = 0.0 if abs(mean) < margin else 1.0
        return out
    test = stats.ttest_1samp(d, 0.0)
    ci = test.confidence_interval(1 - alpha)
    out["ci"] = (float(ci.low), float(ci.high))
    out["p_difference"] = float(test.pvalue)
    if margin is not None:  # TOST: both one-sided nulls (mean <= -margin, mean >= +margin) rejected
        lower = stats.ttest_1samp(d, -margin, alternative="greater").pvalue
        upper = stats.ttest_1samp(d, margin, alternative="less").pvalue
        out["p_equivalence"] = float(max(lower, upper))
    return out


def holm(pvalues: list[float | None]) -> list[float | None]:
    """Holm's step-down adjusted p-values (None stays None; the family is the p-values given)."""
    known = sorted((p, i) for i, p in enumerate(pvalues) if p is not None)
    m, running, out = len(known), 0.0, list(pvalues)
    for k, (p, i) in enumerate(known):
        running = max(running, min(1.0, (m - k) * p))
        out[i] = running
    return out


def seeds_needed(test: Mapping[str, Any], margin: float | None, family: int, alpha: float = ALPHA) -> int | None:
    """The fewest paired seeds at which the measured mean difference and spread would decide the claim under the
    family's strictest Holm step (alpha / family): as a difference, or as an equivalence within the margin.
    None: not within MAX_SEEDS."""
    mean, sd = test["difference"], test["sd"]
    if math.isnan(sd) or sd == 0:
        return None
    level = alpha / max(family, 1)
    for n in range(max(test["seeds"] + 1, 3), MAX_SEEDS + 1):
        se = sd / math.sqrt(n)
        if abs(mean) / se > stats.t.ppf(1 - level / 2, n - 1):
            return n
        if margin is not None and abs(mean) < margin and (margin - abs(mean)) / se > stats.t.ppf(1 - level, n - 1):
            return n
    return None


def verdicts(
    spec: AblationSpec, rows: list[PlannedRow], results: Mapping[str, Mapping | None], noise: Mapping[str, float]
) -> list[dict[str, Any]]:
    """One paired test per claim of the spec (its rows' values on their shared seeds), not yet decided: ``decide``
    applies Holm's correction over every claim of the invocation and writes each verdict."""
    out = []
    for claim in spec.claims:
        margin = spec.margin(claim.metric)
        seeds, a, b = paired_values(claim, rows, results)
        test = paired_test(a, b, margin)
        out.append(
            {
                "claim": str(claim),
                "metric": claim.metric,
                **test,
                "paired_seeds": seeds,
                "margin": margin,
                "direction": holds(claim, 1.0, 0.0),  # True: the claim says a > b
                "inclusive": claim.op in (">=", "<="),
                "noise": noise.get(claim.metric),
            }
        )
    return decide(out) if out else out


def decide(found: list[dict[str, Any]], alpha: float = ALPHA) -> list[dict[str, Any]]:
    """Each claim's verdict, Holm-corrected over ``found`` (the invocation's claims, all tables together):
    reproduced / reversed where the paired difference is significant (its sign against the claim's), equivalent
    where TOST puts it within the margin, else undecided with the seeds that would decide it."""
    family = len(found)
    p_diff = holm([v["p_difference"] for v in found])
    p_eq = holm([v["p_equivalence"] for v in found])
    for v, pd_, pe in zip(found, p_diff, p_eq):
        v["p_difference_holm"], v["p_equivalence_holm"], v["family"] = pd_, pe, family
        v["rule"] = f"paired t-test over shared seeds, Holm over {family} claims, alpha {alpha:g}" + (
            f"; equivalent if TOST within +-{v['margin']:g}" if v["margin"] is not None else ""
        )
        v["seeds_needed"] = None
        if math.isnan(v["difference"]):
            v["verdict"] = "not measured"
        elif v["seeds"] < 2:
            v["verdict"] = f"undecided ({v['seeds']} paired seed(s); a test needs at least 2)"
            v["seeds_needed"] = 3
        elif pd_ is not None and pd_ < alpha:
            v["verdict"] = "reproduced" if (v["difference"] > 0) == v["direction"] else "reversed"
        elif pe is not None and pe < alpha:  # a ">=" / "<=" claim holds when the rows are equivalent
            v["verdict"] = "reproduced (equivalent)" if v.get("inclusive") else "equivalent"
        else:
            v["seeds_needed"] = seeds_needed(v, v["margin"], family, alpha)
            v["verdict"] = "undecided"
    return found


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
