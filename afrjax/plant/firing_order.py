"""The firing order: which cylinder exhausts at which phase of the cycle.

Exhaust phase ``p`` (0..n_cyl-1) is cylinder number ``cylinders[p]``; arrays in *phase
order* hold one entry per phase, arrays in *cylinder order* one per cylinder number
(index ``number - 1``). :class:`FiringOrder` is the one place that converts between them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FiringOrder:
    """Cylinder numbers in firing order (hashable: usable as a static ``jit`` argument).

    ``FiringOrder((1, 3, 4, 2))``; any sequence of numbers is accepted and stored as a tuple
    of ints. ``x_phase = x_cyl[fo.cylinder_of_phase]``, ``x_cyl = x_phase[fo.phase_of_cylinder]``.
    """

    cylinders: tuple[int, ...]

    def __post_init__(self):
        object.__setattr__(self, "cylinders", tuple(int(c) for c in self.cylinders))

    @classmethod
    def of(cls, firing_order) -> "FiringOrder":
        """``firing_order`` itself if it is a :class:`FiringOrder`, else one made from it."""
        return firing_order if isinstance(firing_order, cls) else cls(firing_order)

    @property
    def n_cyl(self) -> int:
        return len(self.cylinders)

    @property
    def cylinder_of_phase(self) -> np.ndarray:
        """Shape (n_cyl,), int: the 0-based cylinder exhausting at each phase (``fo - 1``)."""
        return np.asarray(self.cylinders, dtype=int) - 1

    @property
    def phase_of_cylinder(self) -> np.ndarray:
        """Shape (n_cyl,), int: the phase (position in the firing order) of each 0-based cylinder."""
        return np.asarray([self.phase_of(i + 1) for i in range(self.n_cyl)], dtype=int)

    def phase_of(self, cylinder: int) -> int:
        """The phase of cylinder number ``cylinder``; ValueError if it is not in the order."""
        return self.cylinders.index(int(cylinder))

    def starting_at(self, cylinder: int) -> "FiringOrder":
        """The same order rotated to start at cylinder number ``cylinder``."""
        p = self.phase_of(cylinder)
        return FiringOrder(self.cylinders[p:] + self.cylinders[:p])

    def cylinder_at(self, event, first_cylinder: int | None = None) -> np.ndarray:
        """Cylinder numbers exhausting at events ``event`` (int array) when event 0 is
        ``first_cylinder`` (default the first of the order)."""
        start = 0 if first_cylinder is None else self.phase_of(first_cylinder)
        return np.asarray(self.cylinders)[(np.asarray(event) + start) % self.n_cyl]
