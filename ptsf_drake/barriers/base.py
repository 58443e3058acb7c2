"""The barrier protocol: a C2 function h(p) of a point p in R^3.

The safe set is ``h(p) >= 0`` (paper eq. 5). The filter needs h, its gradient
``dh/dp`` and its Hessian ``d2h/dp2``, which must be positive semidefinite
(eq. 6 as corrected in the errata: the obstacle is convex).
"""

from abc import ABC, abstractmethod

import numpy as np


class Barrier(ABC):
    """A C2 function h(p) whose zero super-level set is safe."""

    name: str = "barrier"

    @abstractmethod
    def value(self, p: np.ndarray) -> float:
        """h(p)."""

    @abstractmethod
    def gradient(self, p: np.ndarray) -> np.ndarray:
        """dh/dp, shape (3,)."""

    @abstractmethod
    def hessian(self, p: np.ndarray) -> np.ndarray:
        """d2h/dp2, shape (3, 3), positive semidefinite."""

    @abstractmethod
    def distance(self, p: np.ndarray) -> float:
        """Signed Euclidean distance of p to the obstacle's surface, in metres."""
