"""scara_drake: the nonlinear H-infinity control of a 4-DOF SCARA robot (Rigatos et al.,
Robotica 2023) as a Drake systems-framework diagram.

Public API::

    from scara_drake import ScaraParameters, ScaraModel, make_plant, default_urdf_path
"""

from scara_drake.model import ScaraModel
from scara_drake.parameters import ModelStructureError, ScaraParameters, default_urdf_path
from scara_drake.plant import add_scara_plant, apply_parameters, make_plant

__all__ = [
    "ModelStructureError",
    "ScaraModel",
    "ScaraParameters",
    "add_scara_plant",
    "apply_parameters",
    "default_urdf_path",
    "make_plant",
]
__version__ = "0.1.0"
