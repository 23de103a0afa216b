"""How sure a difference in real-pair accuracy is: paired bootstrap over the pairs of two
``clidd-eval pose`` result rows measured on the same pairs.

The pairs of one scene share images, a camera and a kind of motion, so they are resampled
within their scene (a stratified bootstrap): each draw keeps every scene's pair count, and
the two rows are scored on the same drawn pairs, which cancels what the pairs have in common
(easy or hard) and leaves the difference of the weights. AUC follows :func:`pose.pose_auc`
exactly (see :func:`auc_of_draws`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BOOTSTRAP_DRAWS = 2000
BOOTSTRAP_SEED = 0
INTERVAL = (5.0, 95.0)  # percentiles: a 90 % interval, the 5th percentile is the ship test


def auc_of_draws(errors: np.ndarray, threshold: float = 10.0) -> np.ndarray:
    """AUC@``threshold`` in percent of each row of ``errors`` (draws, n), as pose_auc: the
    recall curve through (0, 0) and (k-th smallest error, k / n), linear between them, flat
    from the last error below the threshold to the threshold."""
    errors = np.sort(np.asarray(errors, np.float64), axis=1)
    draws, count = errors.shape
    recall = np.arange(1, count + 1) / count
    below = errors < threshold
    previous_error = np.concatenate([np.zeros((draws, 1)), errors[:, :-1]], axis=1)
    previous_recall = np.concatenate([[0.0], recall[:-1]])
    segments = (errors - previous_error) * (recall + previous_recall) / 2 * below
    last = below.sum(axis=1)  # errors below the threshold
    last_error = np.where(last > 0, np.take_along_axis(
        errors, np.maximum(last - 1, 0)[:, None], axis=1)[:, 0], 0.0)
    flat = (threshold - last_error) * last / count
    return (segments.sum(axis=1) + flat) / threshold * 100


def pair_errors(row: dict) -> dict[tuple[str, str, str], float]:
    """{(scene, image A, image B): pose error in degrees} of a clidd-eval pose row."""
    detail = row.get("pairs_detail")
    if not detail:
        raise ValueError(f"row {row.get('method')!r} has no pairs_detail: re-run clidd-eval "
                         "pose (rows written by it hold the per-pair errors)")
    return {(p["scene"], *p["pair"]): float(p["error_deg"]) for p in detail}


def stratified_draws(scenes: list[str], draws: int, seed: int) -> np.ndarray:
    """(draws, n) indices into the n pairs, each draw resampling every scene's pairs with
    replacement and keeping their count."""
    rng = np.random.default_rng(seed)
    scenes = np.asarray(scenes)
    columns = []
    for scene in dict.fromkeys(scenes.tolist()):
        members = np.flatnonzero(scenes == scene)
        columns.append(members[rng.integers(0, len(members), (draws, len(members)))])
    return np.concatenate(columns, axis=1)


@dataclass(frozen=True)
class AucInterval:
    """A row's AUC@10 with its bootstrap interval."""

    auc: float
    low: float
    high: float

    def as_dict(self) -> dict[str, float]:
        return {"AUC@10": self.auc, "interval": [self.low, self.high]}


def auc_interval(row: dict, draws: int = BOOTSTRAP_DRAWS, seed: int = BOOTSTRAP_SEED,
                 threshold: float = 10.0) -> AucInterval:
    """AUC@``threshold`` of one row and its 90 % stratified-bootstrap interval."""
    errors = pair_errors(row)
    keys = list(errors)
    values = np.array([errors[k] for k in keys])
    index = stratified_draws([k[0] for k in keys], draws, seed)
    sampled = auc_of_draws(values[index], threshold)
    low, high = np.percentile(sampled, INTERVAL)
    return AucInterval(float(auc_of_draws(values[None], threshold)[0]), float(low), float(high))


@dataclass(frozen=True)
class PairedComparison:
    """Candidate minus reference on the same pairs, AUC@10 points."""

    delta: float  # on all pairs
    low: float  # 5th percentile of the paired bootstrap
    high: float  # 95th percentile
    per_scene: dict[str, float]  # AUC@10 change within each scene
    leave_one_scene_out: dict[str, float]  # change over all pairs but that scene's
    pairs: int
    draws: int
    seed: int

    @property
    def worst_left_out(self) -> tuple[str, float] | None:
        """The scene whose leaving out hurts the change most; None with one scene."""
        if not self.leave_one_scene_out:
            return None
        scene = min(self.leave_one_scene_out, key=self.leave_one_scene_out.get)
        return scene, self.leave_one_scene_out[scene]

    def as_dict(self) -> dict:
        return {"delta_AUC@10": self.delta, "interval": [self.low, self.high],
                "per_scene": self.per_scene, "leave_one_scene_out": self.leave_one_scene_out,
                "pairs": self.pairs, "draws": self.draws, "seed": self.seed}


def paired_comparison(reference: dict, candidate: dict, draws: int = BOOTSTRAP_DRAWS,
                      seed: int = BOOTSTRAP_SEED, threshold: float = 10.0
                      ) -> PairedComparison:
    """Paired, scene-stratified bootstrap of the candidate's AUC@``threshold`` change."""
    ref, cand = pair_errors(reference), pair_errors(candidate)
    if set(ref) != set(cand):
        missing = sorted(set(ref) ^ set(cand))[:3]
        raise ValueError(f"the two rows were not measured on the same pairs (e.g. {missing}): "
                         "measure both in one clidd-eval pose call")
    keys = list(ref)
    scenes = [k[0] for k in keys]
    ref_values = np.array([ref[k] for k in keys])
    cand_values = np.array([cand[k] for k in keys])
    index = stratified_draws(scenes, draws, seed)
    deltas = auc_of_draws(cand_values[index], threshold) - auc_of_draws(ref_values[index],
                                                                        threshold)
    low, high = np.percentile(deltas, INTERVAL)
    both = np.stack([ref_values, cand_values])
    delta = auc_of_draws(both, threshold)
    per_scene, left_out = {}, {}
    for scene in dict.fromkeys(scenes):
        inside = np.array(scenes) == scene
        within = auc_of_draws(both[:, inside], threshold)
        per_scene[scene] = float(within[1] - within[0])
        if (~inside).any():  # one scene alone has no pairs left without it
            without = auc_of_draws(both[:, ~inside], threshold)
            left_out[scene] = float(without[1] - without[0])
    return PairedComparison(float(delta[1] - delta[0]), float(low), float(high), per_scene,
                            left_out, len(keys), draws, seed)
