"""The paper's published numbers that both the config schema and the plant use.

Kept apart from :mod:`afrjax.plant` so that the config (:mod:`afrjax.config`) does not
depend on the plant (the plant takes these as arguments, the config as defaults).
"""
from __future__ import annotations

#: The paper's eq. 8: air mass flow [kg/h] at 1600 rpm, highest power first.
PAPER_AIRFLOW_COEFFS = (-0.0000209, 0.00444, 0.31, 7.0848)
#: The durations over which the paper's cubic was fitted [deg CA].
PAPER_AIRFLOW_RANGE_DEG = (120.0, 260.0)
#: the speed at which the paper fitted eq. 8 [rpm]
PAPER_AIRFLOW_SPEED_RPM = 1600.0
#: the sensor transport delay the paper assumes: 2 exhaust events at 1600 rpm [s]
PAPER_SENSOR_DELAY_S = 2.0 * 120.0 / (PAPER_AIRFLOW_SPEED_RPM * 4)
