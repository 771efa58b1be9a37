"""Safe flight of a follower VNF that has lost its predecessor (fault handling, not in the paper),
on VnfState batches: law.safe_layer (model/law.py) row by row. The follower flies its VNF like a
forefront VNF whose "operator" levels the flight path and holds the speed (the formulas are in
law.safe_layer's docstring); when fresh data returns the follower law (16), (18) takes over."""

from __future__ import annotations

import numpy as np
from platoon.model import law
from platoon.model.gains import OperatorScale, VnfGains
from platoon.model.states import VnfRates, VnfState
from platoon.model.vnf import arrays, rates_of


def safe_flight_update(x: VnfState, gains: VnfGains, g: float) -> VnfRates:
    """Rates of n VNFs in safe flight (level flight path, constant speed)."""
    G = law.vnf_law(gains, g, OperatorScale())
    rows = zip(*arrays(x), strict=True)
    return rates_of(np.array([law.safe_layer(*row[1:], G) for row in rows]))
