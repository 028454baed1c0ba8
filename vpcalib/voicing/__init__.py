"""Voicings for a song: which position of each chord a player should use.

* ``cost``  the cost config (weights, path samples, motion), the shape cost of a
  candidate at its energy minimum (and the scores of ``vpcalib table --score``), the batched Hermite change features and the
  transition cost, pivot and guide fingers
* ``expected``  planning with a posterior: costs at every θ draw (batched), the
  plan of least expected cost, how often each candidate wins per step
* ``plan``  candidates per chord, dynamic programming over the progression
  (Viterbi; brute force for tests), the plan document and the progression
  ``vpcalib animate --plan`` follows
"""
from vpcalib.core._lazy import attach as _attach

_EXPORTS = {
    "DEFAULT_SAMPLES": "cost",
    "DEFAULT_WEIGHTS": "cost",
    "FingerChange": "cost",
    "SHAPE_TERMS": "cost",
    "TRANSITION_CHUNK": "cost",
    "TRANSITION_QUANTUM": "cost",
    "TransitionFeatures": "cost",
    "VoicingConfig": "cost",
    "change_cost": "cost",
    "finger_change": "cost",
    "finger_places": "cost",
    "format_scores": "cost",
    "load_config": "cost",
    "pair_table": "cost",
    "pose_of": "cost",
    "score_table": "cost",
    "shape_breakdown": "cost",
    "shape_cost": "cost",
    "shape_terms": "cost",
    "transition_features": "cost",
    "DEFAULT_DRAWS": "expected",
    "DRAW_CHUNK": "expected",
    "DRAW_QUANTUM": "expected",
    "DrawSolutions": "expected",
    "PosteriorVoicingResult": "expected",
    "format_posterior": "expected",
    "n_draws": "expected",
    "params_at": "expected",
    "plan_voicings_posterior": "expected",
    "solve_at_draws": "expected",
    "stack_params": "expected",
    "ViterbiResult": "plan",
    "VoicingResult": "plan",
    "brute_force": "plan",
    "candidates": "plan",
    "format_plan": "plan",
    "plan_cost": "plan",
    "plan_document": "plan",
    "plan_voicings": "plan",
    "progression_from_plan": "plan",
    "reachable_steps": "plan",
    "viterbi": "plan",
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
