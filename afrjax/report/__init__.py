"""Reports: run folders, metrics and figures."""
from .rundir import RunDir, new_run_dir

__all__ = ["RunDir", "new_run_dir"]
