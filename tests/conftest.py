import os

import pytest
import torch
from hypothesis import settings

#: hypothesis's example counts: "ci" (the default) is small, seeded and without deadlines;
#: HYPOTHESIS_PROFILE=long searches longer (see tests/optim/test_properties.py)
settings.register_profile("ci", max_examples=15, deadline=None, derandomize=True, print_blob=True)
settings.register_profile("long", max_examples=1000, deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

#: every implementation path DAmsGrad offers, as constructor keywords
PATHS = {
    "single_tensor": dict(foreach=False, fused=False),
    "foreach": dict(foreach=True, fused=False),
    "fused": dict(foreach=False, fused=True),
}
#: the same path of torch.optim.Adam
TORCH_PATHS = {
    "single_tensor": dict(foreach=False, fused=False),
    "foreach": dict(foreach=True, fused=False),
    "fused": dict(foreach=False, fused=True),
}


@pytest.fixture(params=sorted(PATHS))
def path(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@pytest.fixture(params=["whole", "chunked", "compiled", "generated"])
def chunking(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """``chunked``: tensors above 2 elements take the scratch-buffer reduction of the t-momentum,
    those above 4 also its chunks and the fused path's per-tensor kernel calls (the code of large
    CPU tensors). ``compiled``: the same, with DAmsGrad's ``compiled`` on by default and no generated
    step for td-AmsGrad's tensors above 2 elements, so that those above 4 take the reduction inductor
    compiles instead of the chunks (as the tensors that neither generated step takes do), and those of
    up to 2 elements the small tensors' generated step. ``generated``: ``compiled`` on, with
    td-AmsGrad's tensors of up to 2 elements in the small tensors' generated step and the larger ones
    in the large tensors' step (d-AmsGrad's all in one)."""
    from sb3_damsgrad import DAmsGrad
    from sb3_damsgrad.optim import compiled_step, t_momentum

    if request.param in ("chunked", "compiled"):
        monkeypatch.setattr(t_momentum, "_CHUNK", 4)
        monkeypatch.setattr(t_momentum, "_BATCHED", 2)
    if request.param in ("compiled", "generated"):
        monkeypatch.setitem(DAmsGrad.__init__.__kwdefaults__, "compiled", True)
        monkeypatch.setattr(compiled_step, "MAX_NUMEL", 2)
    if request.param == "compiled":
        # rows of 2 elements: a tensor of 5 takes two rows through the compiled loop and its last element through torch's ops
        monkeypatch.setattr(t_momentum, "_ROW", 2)
        monkeypatch.setattr(compiled_step, "LARGE_STEP", False)
    return request.param


@pytest.fixture
def compiled_calls(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The sizes the compiled t-momentum reduction is called with, in order (the function that
    ``sb3_damsgrad.optim.t_momentum._compiled_distance`` returns, spied on); the check that it compiles
    calls it with size 2."""
    from sb3_damsgrad.optim import t_momentum as optimizer_module

    compiled = optimizer_module._compiled_distance()
    calls: list[int] = []

    def spy(*args: torch.Tensor) -> torch.Tensor:
        calls.append(args[0].numel())
        return compiled(*args)

    monkeypatch.setattr(optimizer_module, "_compiled_distance", lambda: spy)
    return calls
