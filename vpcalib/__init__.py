"""vpcalib: calibrate the Virtual Performer hand model from measurement.

Data flows one way: images -> landmarks -> per-photo fits -> calibration ->
posterior -> pose tables / animation / report. The shared core, which every
stage calls and none rewrites:

* :mod:`vpcalib.hand`    degrees of freedom, ranges of motion, kinematics
* :mod:`vpcalib.neck`    guitar neck geometry
* :mod:`vpcalib.chords`  chord libraries and fingertip targets
* :mod:`vpcalib.params`  energy parameters (frozen pytree) and presets
* :mod:`vpcalib.energy`  the energy E = E_f + E_p + E_barre + E_palm
* :mod:`vpcalib.solve`   its minimum, batched
* :mod:`vpcalib.table`   chord-pose tables

``import vpcalib`` is light; import the submodule you need.
"""
__version__ = "0.1.0"
