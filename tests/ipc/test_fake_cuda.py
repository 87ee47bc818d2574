"""The fake CUDA test device (``ipc.fake_cuda``): tagged tensors report cuda:0, mixing with CPU tensors and numpy
conversion raise as on CUDA, ``.cpu()`` gives plain tensors, modules move, and the torch.cuda calls are patched."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from geometry.host import to_numpy
from ipc import fake_cuda

_REAL_CUDA = torch.cuda.is_available()


@pytest.fixture
def fake():
    fake_cuda.install()
    yield
    fake_cuda.uninstall()


def test_factories_and_moves_tag(fake):
    a = torch.zeros(3, device="cuda")
    assert a.device == torch.device("cuda", 0) and a.is_cuda and fake_cuda.is_fake(a)
    assert torch.ones(2).cuda().device.type == "cuda"
    assert torch.ones(2).to("cuda:0").device.type == "cuda"
    assert torch.ones(2).to(device=torch.device("cuda")).device.type == "cuda"
    assert (a + 1).device.type == "cuda" and a.sum().device.type == "cuda"
    assert a.to(torch.float64).device.type == "cuda"
    c = a.cpu()
    assert c.device.type == "cpu" and not fake_cuda.is_fake(c) and type(c) is torch.Tensor
    assert a.to("cpu").device.type == "cpu"


def test_mixing_with_a_cpu_tensor_raises(fake):
    a = torch.zeros(3, device="cuda")
    with pytest.raises(RuntimeError, match="Expected all tensors to be on the same device"):
        a + torch.ones(3)
    with pytest.raises(RuntimeError, match="same device"):
        torch.cat([a, torch.ones(1)])
    with pytest.raises(RuntimeError, match="same device"):
        torch.ones(3)[torch.tensor([0, 1], device="cuda")]
    assert (a + torch.tensor(2.0)).device.type == "cuda"  # a 0-dim CPU scalar is fine, as on CUDA
    assert a[torch.tensor([0, 2])].shape == (2,)  # CPU indices into a CUDA tensor are fine
    a[0:2] = torch.ones(2)  # so is a copy across devices
    assert a.tolist() == [1.0, 1.0, 0.0]


def test_numpy_of_a_cuda_tensor_raises_and_the_helper_copies(fake):
    a = torch.arange(3.0, device="cuda")
    with pytest.raises(TypeError, match="can't convert cuda:0 device type tensor to numpy"):
        a.numpy()
    with pytest.raises(TypeError):
        np.asarray(a)
    np.testing.assert_array_equal(to_numpy(a), [0.0, 1.0, 2.0])
    assert a.cpu().numpy().tolist() == [0.0, 1.0, 2.0]


def test_modules_move_and_train(fake):
    net = torch.nn.Linear(3, 2)
    net.to(device="cuda")
    assert net.weight.device.type == "cuda" and isinstance(net.weight, torch.nn.Parameter)
    x = torch.randn(4, 3, device="cuda")
    opt = torch.optim.Adam(net.parameters(), lr=0.1)
    loss = net(x).square().mean()
    loss.backward()
    assert net.weight.grad.device.type == "cuda"
    opt.step()
    state = copy.deepcopy(opt.state_dict())  # the tuner keeps a copy to roll a bad step back
    assert next(iter(state["state"].values()))["exp_avg"].device.type == "cuda"
    with pytest.raises(RuntimeError, match="same device"):
        net(torch.randn(4, 3))


def test_torch_cuda_is_patched_and_restored(fake):
    assert torch.cuda.is_available() and torch.cuda.device_count() == 1
    assert torch.cuda.get_device_name(0) == fake_cuda.FAKE_NAME
    torch.cuda.synchronize()
    assert fake_cuda.CALLS["synchronize"] == 1 and torch.cuda.max_memory_allocated() == 0
    fake_cuda.uninstall()
    assert torch.cuda.is_available() == _REAL_CUDA
    assert not fake_cuda.installed() and torch.zeros(1).device.type == "cpu"
    fake_cuda.install()


def test_install_from_env(monkeypatch):
    monkeypatch.delenv(fake_cuda.ENV, raising=False)
    assert not fake_cuda.install_from_env()
    monkeypatch.setenv(fake_cuda.ENV, "1")
    try:
        assert fake_cuda.install_from_env() and torch.cuda.is_available()
    finally:
        fake_cuda.uninstall()
    assert not fake_cuda.installed()
