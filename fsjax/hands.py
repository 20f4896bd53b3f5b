"""The hands fsjax plans for, by name: ``fsjax.hands.barrett()``, ``fsjax.hands.synthetic(K)``.

Each returns a :class:`fsjax.hand.Hand` (its MJCF, kinematics, joint limits and fingertip
pads); a new hand is one more function here returning a ``Hand``.
"""

from __future__ import annotations

from fsjax.hand import Hand
from fsjax.hand import barrett
from fsjax.hand import synthetic_hand as synthetic

__all__ = ["Hand", "barrett", "synthetic"]
