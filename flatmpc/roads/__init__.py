"""Road profiles: disturbances with analytic time derivatives (protocol in :mod:`.base`).

==================  ========================================================================
name                what
==================  ========================================================================
Disturbance         the protocol: ``name``, ``nd``, ``max_order``, ``evaluate(t, order)``
PaperRoad           the source paper's road, eqs. 16-17 (ripple, 10 cm bump and pothole)
Bump, Pothole       one (1 - cos) obstacle of given height/depth, length, speed and start
ISO8608Road         random road of ISO 8608 class A-H (sum of sinusoids, seeded)
CSVRoad             sampled (time, height) data, quintic smoothing spline
ZeroDisturbance     d = 0 on nd channels (no road)
AxleRoad            a one-channel road under a vehicle's front and rear axle, the rear delayed
make_road           build one by name (``road_names()``), e.g. ``make_road("iso8608:C")``
resolve_road        None / name / Disturbance -> a Disturbance with the system's nd
plot_road           matplotlib plot of height and derivatives
==================  ========================================================================
"""

from flatmpc.roads.axles import AxleRoad
from flatmpc.roads.base import Disturbance
from flatmpc.roads.bump import Bump, Pothole
from flatmpc.roads.csv_road import CSVRoad
from flatmpc.roads.iso8608 import ISO8608_CLASSES, ISO8608Road, iso8608_band_variance, iso8608_psd
from flatmpc.roads.paper import PaperRoad
from flatmpc.roads.plot import plot_road
from flatmpc.roads.registry import make_road, resolve_road, road_names
from flatmpc.roads.zero import ZeroDisturbance

__all__ = [
    "ISO8608_CLASSES",
    "AxleRoad",
    "Bump",
    "CSVRoad",
    "Disturbance",
    "ISO8608Road",
    "PaperRoad",
    "Pothole",
    "ZeroDisturbance",
    "iso8608_band_variance",
    "iso8608_psd",
    "make_road",
    "plot_road",
    "resolve_road",
    "road_names",
]
