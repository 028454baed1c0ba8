"""vpcalib: calibrate the Virtual Performer hand model from measurement.

Data flows one way: images -> landmarks -> per-photo fits -> calibration ->
posterior -> pose tables / animation / report. The shared core, which every
stage calls and none rewrites:

* :mod:`vpcalib.core.hand`    degrees of freedom, ranges of motion, kinematics
* :mod:`vpcalib.core.neck`    guitar neck geometry
* :mod:`vpcalib.core.chords`  chord libraries and fingertip targets
* :mod:`vpcalib.core.params`  energy parameters (frozen pytree) and presets
* :mod:`vpcalib.core.energy`  the energy E = E_f + E_p + E_barre + E_palm
* :mod:`vpcalib.core.solve`   its minimum, batched
* :mod:`vpcalib.core.table`   chord-pose tables

``import vpcalib`` is light; import the submodule you need.
"""
__version__ = "0.1.0"
