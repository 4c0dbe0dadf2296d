"""The paper's experiment grid from one YAML file: plan its steps, run them here or on Ray, report the results."""

from sb3_hjsafe.grid.plan import Plan, Step, plan_grid
from sb3_hjsafe.grid.run import BACKENDS, GridStepError, grid_status, run_grid
from sb3_hjsafe.grid.spec import MODES, TRAININGS, GridError, GridSpec, load_grid, parse_grid

__all__ = [
    "BACKENDS",
    "MODES",
    "TRAININGS",
    "GridError",
    "GridSpec",
    "GridStepError",
    "Plan",
    "Step",
    "grid_status",
    "load_grid",
    "parse_grid",
    "plan_grid",
    "run_grid",
]
