import numpy as np
import pytest

from stochmpc import ChanceConstraint, LinearSystem, box_constraints, make_noise


@pytest.fixture
def academic():
    system = LinearSystem([[1.6, 1.1], [-0.7, 1.2]], [[1.0], [1.0]], np.eye(2))
    noise = make_noise("truncated-gaussian", np.eye(2) / 144, bound=0.2236)
    return system, noise, [ChanceConstraint("state", [1.0, 0.1364], 0.5, 0.2)]


@pytest.fixture
def double_integrator():
    A = np.array([[1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    B = np.array([[0.5, 0], [0, 0.5], [1, 0], [0, 1.0]])
    F = np.array([[0.1, 0], [0, 0.1], [0, 0], [0, 0]])
    cons = (box_constraints("state", [-5, -3.5, -np.inf, -np.inf], [5, 3.5, np.inf, np.inf], 0.1, 4)
            + box_constraints("input", [-1, -1], [1, 1], 0.2, 2))
    return LinearSystem(A, B, F), make_noise("gaussian", np.eye(2)), cons
