"""Tiny policy variants shared by the policy tests (precomputed VLM tokens, no backbone)."""

import pytest

from pointact.policy import Gr00tConfig, PointACTConfig

from ._synth import TOKEN_DIM

VARIANTS = {
    "pointact_regression": lambda **kw: PointACTConfig.tiny(vlm=None, vlm_token_dim=TOKEN_DIM, state_dim=3,
                                                            action_dim=2, **kw),
    "pointact_classification": lambda **kw: PointACTConfig.tiny(head="classification", vlm=None,
                                                                vlm_token_dim=TOKEN_DIM, state_dim=3, **kw),
    "gr00t": lambda **kw: Gr00tConfig.tiny(vlm=None, vlm_token_dim=TOKEN_DIM, state_dim=3, action_dim=2, **kw),
    "gr00t_point": lambda **kw: Gr00tConfig.tiny(use_points="last_stage", vlm=None, vlm_token_dim=TOKEN_DIM,
                                                 state_dim=3, action_dim=2, **kw),
    "gr00t_multiscale": lambda **kw: Gr00tConfig.tiny(use_points="multiscale", vlm=None,
                                                      vlm_token_dim=TOKEN_DIM, state_dim=3, action_dim=2, **kw),
}


@pytest.fixture(params=sorted(VARIANTS))
def variant(request):
    return request.param
