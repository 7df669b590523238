"""Named build presets of `dbicp dataset`: the initial-guess strategy, guesses per pair and
ICP settings a data set is built with, so that they live in one place.

- DEFAULT (no --preset): the node's constant-velocity prior, 2 guesses per pair, the node's
  ICP settings (ICPConfig(): normals from 30 neighbours, the fine pass).
- "realtime": models/realtime.pt's data (scripts/recipes/realtime.yaml): the paper strategy
  (0.3) and the constant-velocity prior, 4 guesses, 10-neighbour normals, one pass.
- "v2": the mixture with a heavy tail (paper 0.25, wide 0.1, else constant velocity), 4
  guesses, 10-neighbour normals, one pass; models/v2_4.pt's lineage (scripts/recipes/v2_4.yaml),
  its later stages with `--config` naming their chain.
Explicit options override a preset's values (--config replaces its ICP settings); the
strategies are in docs/architecture.md's module notes.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from dbicp_ros.errors import ConfigError


@dataclass(frozen=True)
class BuildPreset:
    """strategy: initial-guess strategy name (dbicp_ros.dataset.STRATEGIES);
    strategy_params: its parameters (make_strategy keywords); guesses: K per pair;
    icp_config: ICPConfig fields to set (empty: ICPConfig() defaults)."""

    name: str
    strategy: str
    guesses: int
    strategy_params: dict = field(default_factory=dict)
    icp_config: dict = field(default_factory=dict)


# The paper's ICP as the presets realtime and v2 built their data: normals from 10 neighbours,
# one pass (no fine pass: icp.fine_correspondence_distance 0).
PAPER_CHAIN = {"normal_neighbours": 10, "fine_correspondence_distance": 0.0}
DEFAULT = BuildPreset(name="default", strategy="constant-velocity", guesses=2)
PRESETS = {
    "realtime": BuildPreset(name="realtime", strategy="mixture", guesses=4,
                            strategy_params={"paper_fraction": 0.3}, icp_config=dict(PAPER_CHAIN)),
    "v2": BuildPreset(name="v2", strategy="mixture", guesses=4,
                      strategy_params={"paper_fraction": 0.25, "wide_fraction": 0.1},
                      icp_config=dict(PAPER_CHAIN)),
}


def get_preset(name: str | None) -> BuildPreset:
    """The preset `name` (None: DEFAULT); ConfigError for an unknown name."""
    if name is None:
        return DEFAULT
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown --preset {name!r}; known: {', '.join(PRESETS)}") from None
