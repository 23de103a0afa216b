"""Variant table of the paper (Table "Network configurations") and the ablation switches."""
from __future__ import annotations

from dataclasses import dataclass, replace

PREDICTORS = ("cross", "single")
SAMPLERS = ("independent", "shared")


@dataclass(frozen=True)
class CliddConfig:
    """Architecture hyper-parameters of one CLIDD variant."""

    name: str
    c1: int
    c2: int
    c3: int
    r2: int
    r3: int
    c_det: int
    m: int
    c_desc: int
    predictor: str = "cross"
    sampler: str = "independent"
    max_offset: float = 128.0

    def __post_init__(self) -> None:
        if self.predictor not in PREDICTORS:
            raise ValueError(f"predictor must be one of {PREDICTORS}, got {self.predictor!r}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {self.sampler!r}")

    @property
    def channels(self) -> tuple[int, int, int]:
        return (self.c1, self.c2, self.c3)

    @property
    def c_sum(self) -> int:
        return self.c1 + self.c2 + self.c3

    @property
    def predictor_in(self) -> int:
        """Channels the offset predictor reads: all levels (cross) or level 1 only (single)."""
        return self.c_sum if self.predictor == "cross" else self.c1

    @property
    def offset_sets(self) -> int:
        """Independent offset sets: one per level, or one shared by all levels."""
        return 3 if self.sampler == "independent" else 1


def _variant(name, c1, c2, c3, r2, r3, c_det, m, c_desc) -> CliddConfig:
    return CliddConfig(name, c1, c2, c3, r2, r3, c_det, m, c_desc)


VARIANTS: dict[str, CliddConfig] = {
    cfg.name: cfg
    for cfg in (
        _variant("A48", 4, 4, 4, 1, 1, 4, 4, 48),
        _variant("N64", 8, 8, 8, 1, 1, 8, 8, 64),
        _variant("T64", 8, 16, 24, 1, 1, 8, 8, 64),
        _variant("S64", 8, 24, 32, 1, 1, 8, 16, 64),
        _variant("M64", 16, 32, 48, 1, 1, 8, 16, 64),
        _variant("L64", 16, 48, 96, 1, 1, 8, 16, 64),
        _variant("G128", 16, 64, 256, 1, 1, 8, 32, 128),
        _variant("E128", 16, 64, 256, 2, 2, 8, 32, 128),
        _variant("U128", 32, 128, 256, 2, 2, 8, 32, 128),
    )
}

# Parameter counts printed in the paper (deployment form, millions), per part.
PAPER_PARAMS_M: dict[str, tuple[float, float, float, float]] = {
    "A48": (0.00123, 0.00036, 0.003, 0.004),
    "N64": (0.00448, 0.00109, 0.014, 0.019),
    "T64": (0.015, 0.00128, 0.027, 0.043),
    "S64": (0.026, 0.00141, 0.072, 0.100),
    "M64": (0.058, 0.00167, 0.108, 0.168),
    "L64": (0.166, 0.00218, 0.179, 0.347),
    "G128": (0.809, 0.00359, 1.441, 2.254),
    "E128": (2.063, 0.00359, 1.441, 3.508),
    "U128": (2.612, 0.00423, 1.784, 4.400),
}

# GFLOPs column of the paper's runtime table (480x640 input).
PAPER_GFLOPS: dict[str, float] = {
    "A48": 0.08, "N64": 0.26, "T64": 0.29, "S64": 0.35, "M64": 0.86,
    "L64": 1.03, "G128": 2.60, "E128": 3.31, "U128": 7.12,
}


def get_config(variant: str | CliddConfig, **overrides) -> CliddConfig:
    """Look up a variant by name (case-insensitive); keyword overrides set ablation switches."""
    if isinstance(variant, CliddConfig):
        cfg = variant
    else:
        key = str(variant).upper()
        if key not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; choose one of {', '.join(VARIANTS)}")
        cfg = VARIANTS[key]
    return replace(cfg, **overrides) if overrides else cfg
