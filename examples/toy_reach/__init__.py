"""A robot added from outside pointact (docs/extending.md): its environment (``toy_reach.env``,
registered as ``toy-reach`` on import) and its dataset format (``toy_reach.convert``: the robot's
recordings -> an episode store)."""
