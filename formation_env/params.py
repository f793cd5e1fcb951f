"""Physical parameters of the differential-drive robot (dissertation Table 1).

Only the primary quantities are stored; every derived quantity (total mass, inertia, the reduced
inertia matrix M̄ of Eq. 35, the Coriolis coefficient of C̄) is a computed property, so a change of a
primary value can never leave a derived one stale.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from .numbers import check_real

__all__ = ["RobotParams"]


@dataclass(frozen=True)
class RobotParams:
    """Primary parameters of one wheeled mobile robot (SI units).

    Attributes
    ----------
    m_p : platform mass without wheels and actuators [kg]
    m_w : mass of one wheel with its actuator [kg]
    J_zp : platform moment of inertia about the vertical axis [kg·m²]
    J_zw : wheel moment of inertia about the vertical axis [kg·m²]
    b : half the axle length (wheel-centre to axle midpoint A) [m]
    D : distance from the axle midpoint A to the point C (centre of mass), ahead of the axle [m]
    r : wheel radius [m]
    N_g : gear ratio [-]
    """

    m_p: float = 4.385
    m_w: float = 0.0575
    J_zp: float = 0.05
    J_zw: float = 0.002
    b: float = 0.125
    D: float = 0.11
    r: float = 0.05
    N_g: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, check_real("RobotParams", f.name, getattr(self, f.name), positive=True))

    @property
    def m(self) -> float:
        """Total mass m = m_p + 2 m_w [kg]."""
        return self.m_p + 2.0 * self.m_w

    @property
    def J(self) -> float:
        """Moment of inertia about C: J = J_zp + 2 J_zw + m_w (2D² + 2b²) [kg·m²]."""
        return self.J_zp + 2.0 * self.J_zw + self.m_w * (2.0 * self.D**2 + 2.0 * self.b**2)

    @property
    def r_over_2b(self) -> float:
        """The ratio r / (2b) that maps wheel speeds to the yaw rate [-]."""
        return self.r / (2.0 * self.b)

    @property
    def M_bar(self) -> np.ndarray:
        """Reduced inertia matrix M̄ of Eq. 35, shape (2, 2) [kg·m²]."""
        k = self.r_over_2b
        m, b, D, J = self.m, self.b, self.D, self.J
        return k**2 * (
            m * np.array([[b**2 + D**2, b**2 - D**2], [b**2 - D**2, b**2 + D**2]])
            + J * np.array([[1.0, -1.0], [-1.0, 1.0]])
        )

    @property
    def M_bar_inv(self) -> np.ndarray:
        """Inverse of M̄, shape (2, 2)."""
        return np.linalg.inv(self.M_bar)

    @property
    def c_bar(self) -> float:
        """Coefficient of C̄Φ = c̄ · S_wᵀ Φ: c̄ = 2 m b D (r/2b)² [kg·m²] (the text's stray 'd' dropped)."""
        return 2.0 * self.m * self.b * self.D * self.r_over_2b**2
