"""The core: the hand model, its energy and the energy's minimum.

Every stage calls these; none re-implements them.

* ``hand``         degrees of freedom, ranges of motion, segment lengths, kinematics
* ``neck``         guitar neck geometry (frets, string fan, press points)
* ``chords``       chord libraries and fingertip targets
* ``params``       energy parameters (frozen pytree) and presets
* ``player``       a player: hand plus parameters (synthetic players)
* ``energy``       E = E_f + E_p + E_barre + E_palm, and its structured Hessian
* ``lm``           box-projected Levenberg-Marquardt
* ``solve``        the energy minimum, batched (``ik`` gives its start)
* ``continuation`` minima at nearby parameters from a solved anchor
* ``implicit``     implicit differentiation of the minimum
* ``table``        chord-pose tables
* ``io``, ``errors``  schema-checked atomic JSON, boundary errors
* ``compile_note`` the "compiling the … (first run only)" line of long stages
* ``compile_options`` XLA's options for every program (set in ``_jax``)
* ``aot``          traced programs kept on disk: a warm start neither traces nor lowers
"""
from vpcalib.core._lazy import attach as _attach

_EXPORTS = {
    "Analysis": "chords",
    "ChordPosition": "chords",
    "ChordTargets": "chords",
    "analyse": "chords",
    "chord_name": "chords",
    "load_library": "chords",
    "random_positions": "chords",
    "select": "chords",
    "stack_targets": "chords",
    "Anchor": "continuation",
    "NearMinima": "continuation",
    "certified": "continuation",
    "make_anchor": "continuation",
    "near_minima": "continuation",
    "Args": "energy",
    "EnergyTerms": "energy",
    "energy": "energy",
    "energy_f": "energy",
    "energy_hessian": "energy",
    "energy_terms": "energy",
    "grad_energy_f": "energy",
    "pack": "energy",
    "palm_prior_mean": "energy",
    "residuals": "energy",
    "unpack": "energy",
    "InputError": "errors",
    "HandGeometry": "hand",
    "angles_rad": "hand",
    "forward_kinematics": "hand",
    "hand_from_length": "hand",
    "hand_length_of": "hand",
    "landmarks_palm": "hand",
    "normalise_angles": "hand",
    "palm_rotation": "hand",
    "rotation_matrix": "hand",
    "finger_ik": "ik",
    "initial_guess": "ik",
    "argmin_batch": "implicit",
    "fixed_point_map": "implicit",
    "fixed_point_residual": "implicit",
    "fixed_point_vjp": "implicit",
    "make_argmin": "implicit",
    "make_at_solution": "implicit",
    "atomic_write_bytes": "io",
    "load_schema": "io",
    "publish": "io",
    "read_json": "io",
    "schema_path": "io",
    "validate": "io",
    "write_json": "io",
    "CORRECTOR": "lm",
    "Damping": "lm",
    "GAUSS_NEWTON": "lm",
    "JOINT": "lm",
    "LMResult": "lm",
    "NEWTON": "lm",
    "NEWTON_LM": "lm",
    "OUTER": "lm",
    "accept": "lm",
    "box_lm": "lm",
    "box_newton": "lm",
    "damped": "lm",
    "dense_solver": "lm",
    "free_set": "lm",
    "freeze_crossing": "lm",
    "marquardt_diag": "lm",
    "masked": "lm",
    "next_damping": "lm",
    "predicted_decrease": "lm",
    "projected_step": "lm",
    "ridge": "lm",
    "schur_solver": "lm",
    "NeckGeometry": "neck",
    "EnergyParams": "params",
    "load_params": "params",
    "paper": "params",
    "params_from_doc": "params",
    "Player": "player",
    "default_player": "player",
    "load_player": "player",
    "random_player": "player",
    "save_player": "player",
    "LevenbergMarquardt": "solve",
    "NewtonResult": "solve",
    "Solution": "solve",
    "box_bounds": "solve",
    "minimize": "solve",
    "minimize_batch": "solve",
    "newton_polish": "solve",
    "newton_refine": "solve",
    "projected_gradient": "solve",
    "solve_y": "solve",
    "build_table": "table",
    "format_summary": "table",
    "progress_printer": "table",
    "solve_positions": "table",
    "summary_counts": "table",
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
