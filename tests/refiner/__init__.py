from services.refiner.optimize import RefineParams


def paper_params(**kw) -> RefineParams:
    """The paper's free-time formulation with hard waypoints, which the optimizer tests were
    written against (RefineParams' own defaults are the service's: fixed time, soft waypoints)."""
    return RefineParams(**{"time_mode": "free", "waypoint_weight": None, **kw})
