"""Players: a hand (segment lengths) and energy parameters θ.

A synthetic player is the ground truth of every end-to-end test: its chords'
true poses are the core's energy minima under its θ. The player file
(``data_schema/player.schema.json``) lets a user make other players::

    {"format": "vpcalib.player", "version": 1, "name": "...",
     "hand_length_mm": 185.0,
     "hand": {...optional HandGeometry: segments_mm, bases_mm, rom_deg...},
     "params": {...EnergyParams fields...}}

``hand`` overrides the lengths derived from ``hand_length_mm`` when present.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vpcalib.core.errors import InputError
from vpcalib.core.hand import HandGeometry, hand_from_length
from vpcalib.core.io import read_json, write_json
from vpcalib.core.params import ALPHA_MASK, EnergyParams, paper


@dataclass(frozen=True)
class Player:
    """A player: name, hand geometry and energy parameters."""

    name: str
    hand_length_mm: float
    hand: HandGeometry
    params: EnergyParams

    def to_json(self) -> dict:
        return {"format": "vpcalib.player", "version": 1, "name": self.name,
                "hand_length_mm": float(self.hand_length_mm), "hand": self.hand.to_json(),
                "params": self.params.to_json()}


def default_player() -> Player:
    """The built-in synthetic player, whose θ differs clearly from the paper.

    a⁰ shifted by 0.06-0.15 (normalised) per DOF, alpha x 0.3, beta x 3,
    gamma on the distal joints x 5 (gamma_i2, gamma_i3 = 5 instead of 1),
    a slightly smaller hand (178 mm).
    """
    p = paper()
    shift = np.array([[0.10, -0.08, 0.06, 0.08],
                      [0.00, 0.12, -0.10, 0.15],
                      [0.00, 0.10, -0.12, 0.12],
                      [0.00, 0.08, -0.10, 0.10],
                      [0.00, 0.06, -0.08, 0.08]])
    gamma = np.asarray(p.gamma).copy()
    gamma[:, 2:] *= 5.0
    params = p.replace(a0=np.clip(np.asarray(p.a0) + shift, 0.02, 0.98),
                       alpha=np.asarray(p.alpha) * 0.3,
                       beta=np.asarray(p.beta) * 3.0,
                       gamma=gamma)
    return Player(name="default-synthetic", hand_length_mm=178.0, hand=hand_from_length(178.0),
                  params=params)


def random_player(seed: int, *, a0_spread: float = 0.12, log_weight_spread: float = 1.0) -> Player:
    """A random synthetic player (deterministic for ``seed``).

    a⁰ = paper a⁰ + U(-a0_spread, a0_spread) per DOF (clipped to [0.02, 0.98]);
    each of alpha, beta, gamma, eta multiplied by exp(N(0, log_weight_spread))
    per entry; hand length N(185, 8) mm.
    """
    rng = np.random.default_rng(seed)
    p = paper()
    mul = lambda x: np.asarray(x) * np.exp(rng.normal(0.0, log_weight_spread, np.shape(x)))  # noqa: E731
    params = p.replace(
        a0=np.clip(np.asarray(p.a0) + rng.uniform(-a0_spread, a0_spread, (5, 4)), 0.02, 0.98),
        alpha=mul(p.alpha) * ALPHA_MASK, beta=mul(p.beta), gamma=mul(p.gamma), eta=mul(p.eta))
    hl = float(np.clip(rng.normal(185.0, 8.0), 160.0, 210.0))
    return Player(name=f"random-{seed}", hand_length_mm=hl, hand=hand_from_length(hl), params=params)


def load_player(source) -> Player:
    """``"default"`` or a player JSON file."""
    if str(source) == "default":
        return default_player()
    doc = read_json(source, "player")
    hl = float(doc["hand_length_mm"])
    hand = HandGeometry.from_json(doc["hand"]) if "hand" in doc else hand_from_length(hl)
    params = EnergyParams.from_json(doc["params"], path=str(source), where="$.params")
    if np.any(np.asarray(params.a0) < 0) or np.any(np.asarray(params.a0) > 1):
        raise InputError("a0 must lie in [0, 1]", path=str(source), field="$.params.a0")
    return Player(name=doc.get("name", str(source)), hand_length_mm=hl, hand=hand, params=params)


def save_player(player: Player, path) -> None:
    write_json(path, player.to_json(), "player")
