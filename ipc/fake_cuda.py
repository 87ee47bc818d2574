"""A fake CUDA device for tests: tensors that compute on the CPU but say they live on ``cuda:0``.

TEST-ONLY. Nothing in a normal run installs it. It exists so that the suite, on machines without a GPU, runs the
GPU code path (``--device cuda``) and catches what a real GPU would refuse: a CUDA tensor meeting a CPU tensor in
one op, or a CUDA tensor converted to numpy.

Why it lives here and not in ``tests/``: worker processes must install it too (a multiprocess app run under test),
and runtime code never imports ``tests``. ``ipc`` is the lowest package every process entry point already imports;
the hook is :func:`install_from_env`, called by the app's CLI, every worker's entry point
(``app.lifecycle.worker_main``) and ``app.remote``. The variable :data:`ENV` (``ONLINE3R_FAKE_CUDA=1``) turns it on.
Workers fork from a fork server that may have started before a test set the variable, so the app also passes the
mode in each ``WorkerSpec`` (``fake_cuda``), which reaches the workers whatever their environment.

What it does (:func:`install`):

* a :class:`~torch.overrides.TorchFunctionMode` (:class:`FakeCudaMode`) sees every torch call: a ``device`` that
  names CUDA (``"cuda"``, ``"cuda:0"``, ``torch.device("cuda")``, ``0``) is replaced by the CPU and the results
  are *tagged* (:class:`FakeCudaTensor`, whose ``device`` is ``cuda:0``); ``.to("cuda")`` / ``.cuda()`` tag,
  ``.cpu()`` / ``.to("cpu")`` untag; any other op on a tagged input returns tagged outputs;
* an op that mixes a tagged tensor with a plain CPU tensor that is not a scalar (``dim() > 0``) raises
  ``RuntimeError: Expected all tensors to be on the same device`` (CUDA takes 0-dim CPU scalars; indexing a
  tagged tensor with CPU indices and ``copy_`` across devices are allowed, as on CUDA); ``.numpy()`` (and
  ``np.asarray``) of a tagged tensor raise ``TypeError`` as CUDA does;
* ``torch.cuda.is_available`` and the ``torch.cuda`` calls the code makes (``device_count``, ``get_device_name``,
  ``get_device_properties``, ``current_device``, ``set_device``, ``synchronize``, ``empty_cache``,
  ``max_memory_allocated``, ``memory_allocated``, ``reset_peak_memory_stats``, ``mem_get_info``) are replaced;
  :data:`CALLS` counts the calls by name (tests check that a timer synchronised). Memory figures are 0: the fake
  device holds nothing of its own.

Modules moved with ``net.to("cuda")`` keep tagged parameters because the mode turns on torch's
``overwrite_module_params_on_conversion`` (a ``param.data = ...`` swap would drop the tag).

Limits: it checks devices, not CUDA semantics (no streams, no async errors, no real memory), and compiled kernels
(``torch.compile``) are not run on tagged tensors.
"""

from __future__ import annotations

import collections
import os
import threading
from types import SimpleNamespace
from typing import Any

import torch
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten, tree_map

ENV = "ONLINE3R_FAKE_CUDA"
"""Environment variable: ``1`` installs the fake CUDA device at process start (:func:`install_from_env`)."""

CALLS: collections.Counter[str] = collections.Counter()
"""Calls of the patched ``torch.cuda`` functions by name, since :func:`install`."""

FAKE_NAME = "Fake CUDA (CPU)"
"""What ``torch.cuda.get_device_name`` answers."""

_CUDA = torch.device("cuda", 0)
_CPU = torch.device("cpu")
_state = threading.local()
_installed: dict[str, Any] = {}


def _inside() -> bool:
    return getattr(_state, "depth", 0) > 0


class FakeCudaTensor(torch.Tensor):
    """A CPU tensor that reports ``cuda:0`` (outside the mode's own dispatch, where torch internals see the CPU)."""

    __torch_function__ = torch._C._disabled_torch_function_impl

    @property
    def device(self) -> torch.device:  # type: ignore[override]
        return _CPU if _inside() else _CUDA

    @property
    def is_cuda(self) -> bool:  # type: ignore[override]
        return not _inside()

    @property
    def is_cpu(self) -> bool:  # type: ignore[override]
        return _inside()

    def get_device(self) -> int:  # type: ignore[override]
        return -1 if _inside() else 0

    def __deepcopy__(self, memo: dict) -> FakeCudaTensor:
        if id(self) in memo:
            return memo[id(self)]
        out = self.detach().clone().requires_grad_(self.requires_grad)  # through the mode: stays tagged
        memo[id(self)] = out
        return out

    def __repr__(self, *args: Any, **kwargs: Any) -> str:  # type: ignore[override]
        with _Inside():
            return f"FakeCuda({torch.Tensor.__repr__(self.as_subclass(torch.Tensor))})"


class _Inside:
    def __enter__(self) -> None:
        _state.depth = getattr(_state, "depth", 0) + 1

    def __exit__(self, *exc: Any) -> None:
        _state.depth -= 1


def is_fake(t: Any) -> bool:
    """True for a tagged (fake CUDA) tensor."""
    return isinstance(t, FakeCudaTensor)


def _is_cuda_device(d: Any) -> bool | None:
    """True: CUDA; False: another device; None: not a device."""
    if d is None:
        return None
    if isinstance(d, int) and not isinstance(d, bool):
        return True
    if isinstance(d, str):
        return d.split(":")[0] == "cuda"
    if isinstance(d, torch.device):
        return d.type == "cuda"
    return None


def _cpu_device(d: Any) -> Any:
    return _CPU if _is_cuda_device(d) else d


def _tag(x: Any) -> Any:
    if isinstance(x, torch.Tensor) and not isinstance(x, FakeCudaTensor) and x.device.type == "cpu":
        if x.requires_grad and not x.is_leaf:
            return x.as_subclass(FakeCudaTensor)  # keeps the autograd graph
        return torch.Tensor._make_subclass(FakeCudaTensor, x, x.requires_grad)  # a leaf stays a leaf
    return x


def _untag(x: Any) -> Any:
    if isinstance(x, FakeCudaTensor):
        if x.requires_grad and not x.is_leaf:
            return x.as_subclass(torch.Tensor)
        return torch.Tensor._make_subclass(torch.Tensor, x, x.requires_grad)
    return x


def _mixing_error(func: Any) -> RuntimeError:
    name = getattr(func, "__name__", str(func))
    return RuntimeError(f"Expected all tensors to be on the same device, but found at least two devices, cuda:0 and "
                        f"cpu! (when checking argument for {name}; fake CUDA)")


def _check_devices(func: Any, tensors: list[torch.Tensor]) -> None:
    fake = any(isinstance(t, FakeCudaTensor) for t in tensors)
    if not fake:
        return
    for t in tensors:
        if not isinstance(t, FakeCudaTensor) and t.device.type == "cpu" and t.dim() > 0:
            raise _mixing_error(func)


_NUMPY_ERROR = ("can't convert cuda:0 device type tensor to numpy. Use Tensor.cpu() to copy the tensor to host "
                "memory first. (fake CUDA)")
_INDEXING = {torch.Tensor.__getitem__, torch.Tensor.__setitem__}
_CROSS_DEVICE = {torch.Tensor.copy_, torch._has_compatible_shallow_copy_type}
_AS_IS = {torch._C._nn._parse_to}  # parses a "cuda" argument of Module.to: it must come back as CUDA
_NUMPY = {torch.Tensor.numpy, torch.Tensor.__array__}


class FakeCudaMode(TorchFunctionMode):
    """The torch-function mode of the fake CUDA device (see the module's docstring)."""

    def __torch_function__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        kwargs = dict(kwargs or {})
        if func in _AS_IS:
            with _Inside():
                return func(*args, **kwargs)
        if func in _NUMPY:
            if args and isinstance(args[0], FakeCudaTensor):
                raise TypeError(_NUMPY_ERROR)
            return func(*args, **kwargs)
        target: bool | None = None  # True: tag the results; False: untag; None: follow the inputs
        if func is torch.Tensor.cuda:
            args, target = args[:1], True
            kwargs = {k: v for k, v in kwargs.items() if k in ("non_blocking", "memory_format")}
            func = torch.Tensor.to
        elif func is torch.Tensor.cpu:
            target = False
        elif func is torch.Tensor.pin_memory:
            return args[0]
        elif func is torch.Tensor.to:
            args, kwargs, target = _to_args(args, kwargs)
        elif "device" in kwargs:
            cuda = _is_cuda_device(kwargs["device"])
            if cuda is not None:
                target = cuda
                kwargs["device"] = _cpu_device(kwargs["device"])
        tensors = _tensors(args, kwargs)
        if func in _INDEXING:  # CPU indices into a CUDA tensor are fine; CUDA indices into a CPU tensor are not
            index, _ = tree_flatten(args[1] if len(args) > 1 else None)
            if not isinstance(args[0], FakeCudaTensor) and any(isinstance(t, FakeCudaTensor) for t in index):
                raise _mixing_error(func)
        elif func not in _CROSS_DEVICE and target is None:
            _check_devices(func, tensors)
        if target is None:
            target = any(isinstance(t, FakeCudaTensor) for t in tensors)
            if not target:  # the common case: plain tensors in, plain tensors out
                with _Inside():
                    return func(*args, **kwargs)
        with _Inside():
            out = func(*args, **kwargs)
            if func in _CROSS_DEVICE:
                return out
            if func is torch.Tensor.__iter__:
                return iter([_tag(t) if target else t for t in out])
            return tree_map(_tag if target else _untag, out)


def _tensors(args: tuple, kwargs: dict) -> list[torch.Tensor]:
    """The tensors among the arguments (and in lists / tuples of them, two levels deep: ``cat``, indices)."""
    out: list[torch.Tensor] = []
    for a in (*args, *kwargs.values()):
        if isinstance(a, torch.Tensor):
            out.append(a)
        elif isinstance(a, (list, tuple)):
            for b in a:
                if isinstance(b, torch.Tensor):
                    out.append(b)
                elif isinstance(b, (list, tuple)):
                    out.extend(c for c in b if isinstance(c, torch.Tensor))
    return out


def _to_args(args: tuple, kwargs: dict) -> tuple[tuple, dict, bool | None]:
    """``Tensor.to`` arguments with a CUDA device replaced by the CPU, and whether the result is tagged."""
    self, rest = args[0], list(args[1:])
    target: bool | None = isinstance(self, FakeCudaTensor)
    if rest and isinstance(rest[0], torch.Tensor):  # to(other, ...)
        other = rest[0]
        target = isinstance(other, FakeCudaTensor)
        rest = [other.dtype, *rest[1:]]
    elif rest and _is_cuda_device(rest[0]) is not None:
        target = _is_cuda_device(rest[0])
        rest[0] = _cpu_device(rest[0])
    if "device" in kwargs:
        cuda = _is_cuda_device(kwargs["device"])
        if cuda is not None:
            target = cuda
            kwargs["device"] = _cpu_device(kwargs["device"])
    return (self, *rest), kwargs, target


def _patched_cuda() -> dict[str, Any]:
    def counted(name: str, value: Any) -> Any:
        def f(*args: Any, **kwargs: Any) -> Any:
            CALLS[name] += 1
            return value(*args, **kwargs) if callable(value) else value
        f.__name__ = name
        return f

    props = SimpleNamespace(name=FAKE_NAME, total_memory=80 * 2**30, major=9, minor=0, multi_processor_count=132)
    return {
        "is_available": counted("is_available", True),
        "device_count": counted("device_count", 1),
        "current_device": counted("current_device", 0),
        "set_device": counted("set_device", None),
        "get_device_name": counted("get_device_name", FAKE_NAME),
        "get_device_properties": counted("get_device_properties", props),
        "get_device_capability": counted("get_device_capability", (9, 0)),
        "synchronize": counted("synchronize", None),
        "empty_cache": counted("empty_cache", None),
        "max_memory_allocated": counted("max_memory_allocated", 0),
        "max_memory_reserved": counted("max_memory_reserved", 0),
        "memory_allocated": counted("memory_allocated", 0),
        "memory_reserved": counted("memory_reserved", 0),
        "reset_peak_memory_stats": counted("reset_peak_memory_stats", None),
        "mem_get_info": counted("mem_get_info", (80 * 2**30, 80 * 2**30)),
        "is_bf16_supported": counted("is_bf16_supported", True),
    }


def installed() -> bool:
    """True while the fake CUDA device is installed in this process."""
    return bool(_installed)


def install() -> None:
    """Install the fake CUDA device in this process (idempotent): the mode, the ``torch.cuda`` patches."""
    if _installed:
        return
    CALLS.clear()
    patches = _patched_cuda()
    _installed["cuda"] = {k: getattr(torch.cuda, k, None) for k in patches}
    for k, v in patches.items():
        setattr(torch.cuda, k, v)
    _installed["overwrite"] = torch.__future__.get_overwrite_module_params_on_conversion()
    torch.__future__.set_overwrite_module_params_on_conversion(True)
    mode = FakeCudaMode()
    mode.__enter__()
    _installed["mode"] = mode


def uninstall() -> None:
    """Undo :func:`install` (tests that install it in the test process)."""
    if not _installed:
        return
    _installed["mode"].__exit__(None, None, None)
    torch.__future__.set_overwrite_module_params_on_conversion(_installed["overwrite"])
    for k, v in _installed["cuda"].items():
        if v is None:
            delattr(torch.cuda, k)
        else:
            setattr(torch.cuda, k, v)
    _installed.clear()


def requested() -> bool:
    """Whether :data:`ENV` asks for the fake device."""
    return os.environ.get(ENV, "") not in ("", "0")


def install_from_env(*, force: bool = False) -> bool:
    """Install the fake CUDA device when :data:`ENV` is set (or ``force``); returns whether it is installed."""
    if force or requested():
        install()
    return installed()


__all__ = ["CALLS", "ENV", "FakeCudaMode", "FakeCudaTensor", "install", "install_from_env", "installed", "is_fake",
           "requested", "uninstall"]
