"""State ordering: the paper's x (eq. 11) versus Drake's [q; v].

The paper orders the state as x = [theta1, dtheta1, theta2, dtheta2, theta3, dtheta3,
theta4, dtheta4]; a MultibodyPlant orders it [q1..q4, v1..v4]. With the joint order that
:func:`scara_drake.robot.plant.scara_joints` enforces, paper index k holds Drake index
``DRAKE_INDEX_OF_PAPER[k]``.
"""

import numpy as np

#: x_paper = x_drake[DRAKE_INDEX_OF_PAPER]
DRAKE_INDEX_OF_PAPER = np.array([0, 4, 1, 5, 2, 6, 3, 7])
#: x_drake = x_paper[PAPER_INDEX_OF_DRAKE]
PAPER_INDEX_OF_DRAKE = np.argsort(DRAKE_INDEX_OF_PAPER)
#: positions theta1..theta4 and velocities within the paper's x
POSITION_INDICES = np.array([0, 2, 4, 6])
VELOCITY_INDICES = np.array([1, 3, 5, 7])
STATE_NAMES = tuple(f"x{i}" for i in range(1, 9))
INPUT_NAMES = tuple(f"u{i}" for i in range(1, 5))


def paper_from_drake(x_drake):
    """Reorder Drake's [q; v] (last axis of length 8) into the paper's x of eq. (11)."""
    return np.asarray(x_drake)[..., DRAKE_INDEX_OF_PAPER]


def drake_from_paper(x_paper):
    """Reorder the paper's x (last axis of length 8) into Drake's [q; v]."""
    return np.asarray(x_paper)[..., PAPER_INDEX_OF_DRAKE]


def paper_matrix_from_drake(a_drake, columns: bool = True):
    """Reorder a Jacobian from Drake's state order to the paper's (rows, and columns if square)."""
    a = np.asarray(a_drake)[..., DRAKE_INDEX_OF_PAPER, :]
    return a[..., DRAKE_INDEX_OF_PAPER] if columns else a


def split(x_paper):
    """(q, v) from the paper's x: joint positions and velocities, each (..., 4)."""
    x = np.asarray(x_paper)
    return x[..., POSITION_INDICES], x[..., VELOCITY_INDICES]


def join(q, v):
    """The paper's x from joint positions and velocities."""
    q, v = np.broadcast_arrays(np.asarray(q, float), np.asarray(v, float))
    x = np.empty(q.shape[:-1] + (8,))
    x[..., POSITION_INDICES] = q
    x[..., VELOCITY_INDICES] = v
    return x
