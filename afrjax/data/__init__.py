"""Data: event logs, the CSV layout, measurement import (scenarios: :mod:`afrjax.workflows.scenarios`)."""
