"""scara_drake: the nonlinear H-infinity control of a 4-DOF SCARA robot (Rigatos et al.,
Robotica 2023) as a Drake systems-framework diagram.

Public API::

    from scara_drake import ScaraParameters, ScaraModel, make_plant, default_urdf_path
    from scara_drake import Scenario, load_scenario, build_closed_loop, simulate

The names are loaded on first use (PEP 562), so ``import scara_drake.base.errors`` or the
command line's ``--help`` does not pay for pydrake, scipy and matplotlib.
"""

import sys
import types
from importlib import import_module

__version__ = "0.3.0"

from scara_drake.base.textlocale import ensure_utf8 as _ensure_utf8  # noqa: E402

_ensure_utf8()  # pydrake does not import under an ASCII locale otherwise (textlocale.py)

#: public name -> the module that defines it
_EXPORTS = {
    "ScaraError": "scara_drake.base.errors",
    "ModelStructureError": "scara_drake.base.errors",
    "ScaraModel": "scara_drake.robot.model",
    "ScaraParameters": "scara_drake.robot.parameters",
    "default_urdf_path": "scara_drake.robot.plant",
    "add_scara_plant": "scara_drake.robot.plant",
    "apply_parameters": "scara_drake.robot.plant",
    "make_plant": "scara_drake.robot.plant",
    "Scenario": "scara_drake.sim.scenario",
    "RobotConfig": "scara_drake.sim.scenario",
    "EstimatorConfig": "scara_drake.sim.scenario",
    "load_scenario": "scara_drake.sim.scenario",
    "add_scara_station": "scara_drake.sim.station",
    "build_closed_loop": "scara_drake.sim.closed_loop",
    "simulate": "scara_drake.sim.simulate",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'scara_drake' has no attribute {name!r}")


def __dir__():
    return __all__


class _Package(types.ModuleType):
    """``simulate`` is a function of the API and was the name of a submodule at the package's top:
    importing that submodule made ``from scara_drake import simulate`` return the module, depending
    on import order. The module is ``scara_drake.sim.simulate`` now, which sets no attribute of the
    package; the guard stays for any submodule named as a public function: the package keeps the
    function, the module stays in ``sys.modules``."""

    def __setattr__(self, name, value):
        if (isinstance(value, types.ModuleType) and _EXPORTS.get(name) == value.__name__
                and callable(getattr(value, name, None))):
            value = getattr(value, name)
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
