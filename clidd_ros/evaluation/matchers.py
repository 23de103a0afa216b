"""Matcher settings measured on real pairs: which settings each variant's shipped file gets.

``clidd-eval pose --matchers SPEC,SPEC,...`` detects every image once per method and matches
each pair with every setting (``evaluate_matchers`` in :mod:`.pose`), one result row per
(method, setting). :func:`choose_settings` reads those rows and, for each variant, keeps the
reference setting (the matcher node's fixed default, :data:`REFERENCE`) unless another setting
is better beyond the noise of the pairs, by the rule that ships weights
(``clidd-train ship``): the 5th percentile of the paired, scene-stratified bootstrap of the
AUC@10 change above zero and no scene whose leaving out turns the change negative. Among the
settings that pass, the one with the highest AUC@10. The choice goes into the weights
manifest (``clidd-train record --matchers``) and ``method: auto`` uses it.
"""
from __future__ import annotations

from dataclasses import fields

from ..pipeline import MatchSettings
from .compare import BOOTSTRAP_DRAWS, BOOTSTRAP_SEED, paired_comparison

REFERENCE = MatchSettings("dual_softmax", 20.0, 0.01, 0.0)
# The grid `--matchers grid` compares: the reference, plain MNN (the accuracy protocol's
# matcher), MNN with Lowe's ratio, and dual-softmax a little sharper, softer or stricter.
DEFAULT_SPECS = ("mnn", "mnn:ratio=0.95", "dual_softmax", "dual_softmax:threshold=0.1",
                 "dual_softmax:temperature=10", "dual_softmax:temperature=50")
_MNN_DEFAULTS = {"threshold": 0.0}  # MNN keeps every mutual pair unless a threshold is given


def parse_spec(text: str) -> MatchSettings:
    """``METHOD[:NAME=VALUE...]`` -> MatchSettings, e.g. ``mnn:ratio=0.9`` or
    ``dual_softmax:temperature=20:threshold=0.1``; ValueError naming what is wrong."""
    method, *assignments = text.strip().split(":")
    values = {"method": method, **(_MNN_DEFAULTS if method == "mnn" else {})}
    names = {f.name for f in fields(MatchSettings)} - {"method"}
    for assignment in assignments:
        name, sep, value = assignment.partition("=")
        if not sep or name not in names:
            raise ValueError(f"matcher {text!r}: {assignment!r} is not NAME=VALUE with NAME one "
                             f"of {', '.join(sorted(names))}")
        try:
            values[name] = float(value)
        except ValueError:
            raise ValueError(f"matcher {text!r}: {name} must be a number, got {value!r}") from None
    settings = REFERENCE.updated(values)
    problem = settings.problem(allow_auto=False)
    if problem:
        raise ValueError(f"matcher {text!r}: {problem}")
    return settings


def spec_of(settings: MatchSettings) -> str:
    """The shortest spec that :func:`parse_spec` reads back as ``settings``."""
    base = parse_spec(settings.method)
    changed = [f"{f.name}={getattr(settings, f.name):g}" for f in fields(MatchSettings)
               if f.name != "method" and getattr(settings, f.name) != getattr(base, f.name)]
    return ":".join([settings.method, *changed])


def choose_settings(rows: list[dict], draws: int = BOOTSTRAP_DRAWS, seed: int = BOOTSTRAP_SEED
                    ) -> dict[str, dict]:
    """{variant: manifest ``matcher`` record} from ``clidd-eval pose --matchers`` rows of the
    shipped files (rows carry ``variant``, ``weights_sha256``, ``match_settings`` and per-pair
    errors). A variant without a row of the reference setting is left out."""
    reference_spec = spec_of(REFERENCE)
    by_variant: dict[str, list[dict]] = {}
    for row in rows:
        if row.get("variant") and row.get("match_settings"):
            by_variant.setdefault(row["variant"], []).append(row)
    choices = {}
    for variant, candidates in by_variant.items():
        reference = next((r for r in candidates if r["matcher"] == reference_spec), None)
        if reference is None:
            continue
        measured, passing = {}, []
        for row in candidates:
            if row is reference:
                continue
            comparison = paired_comparison(reference, row, draws, seed)
            worst = comparison.worst_left_out
            measured[row["matcher"]] = {
                "AUC@10": row["AUC@10"], "delta_AUC@10": comparison.delta,
                "interval": [comparison.low, comparison.high],
                "worst_left_out": worst and {"scene": worst[0], "delta_AUC@10": worst[1]}}
            if comparison.low > 0 and (worst is None or worst[1] >= 0):
                passing.append(row)
        best = max(passing, key=lambda r: r["AUC@10"], default=reference)
        choices[variant] = {
            "settings": best["match_settings"], "spec": best["matcher"],
            "AUC@10": best["AUC@10"], "weights_sha256": best["weights_sha256"],
            "reference": {"spec": reference_spec, "AUC@10": reference["AUC@10"]},
            "others": measured, "draws": draws, "seed": seed,
            "rule": "the reference unless a setting's paired AUC@10 change has its 5th "
                    "percentile > 0 and no scene left out makes it negative; then the best "
                    "such setting"}
    return choices
