"""Motion between chords: the paper's Hermite animator and its previews.

* ``animate``  progressions, the Hermite motion (eqs. 4-6), frames
* ``rig``      named bones, rest pose, one local rotation per joint (VMC, glTF, BVH)
* ``plots``    matplotlib previews of chord shapes and motion
"""
from vpcalib.core._lazy import attach as _attach

_EXPORTS = {
    "DEFAULT_CHANGE_S": "animate",
    "Frames": "animate",
    "HERMITE_M": "animate",
    "MotionParams": "animate",
    "MotionPlan": "animate",
    "Progression": "animate",
    "ProgressionItem": "animate",
    "TablePoses": "animate",
    "Transition": "animate",
    "animate_progression": "animate",
    "check_frames": "animate",
    "cubic_range": "animate",
    "end_velocities": "animate",
    "evaluate": "animate",
    "evaluate_derivative": "animate",
    "frame_times": "animate",
    "frames_to_json": "animate",
    "generate_frames": "animate",
    "hermite": "animate",
    "hermite_coefficients": "animate",
    "limit_velocities": "animate",
    "load_progression": "animate",
    "load_table": "animate",
    "paper_motion": "animate",
    "parse_progression": "animate",
    "plan_progression": "animate",
    "poses_at": "animate",
    "poses_from_table": "animate",
    "progression_from_json": "animate",
    "straight_line": "animate",
    "transition": "animate",
    "transition_from_state": "animate",
    "BONES": "rig",
    "JOINT_BONES": "rig",
    "local_rotations": "rig",
    "rest_translations": "rig",
    "MotionFigure": "plots",
    "angles_vs_time": "plots",
    "chord_still_3d": "plots",
    "energy_along_change": "plots",
    "save_animation": "plots",
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
