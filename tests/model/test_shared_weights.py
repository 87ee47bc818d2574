"""One copy of the frozen weights (model/shared_weights.py): the network built on the packed buffer computes what the
original does, every user in a process gets the same parameter storage, and a worker process maps the parent's
buffer instead of receiving a copy."""

from __future__ import annotations

import multiprocessing as mp

import pytest
import torch

import model
from model.shared_weights import SharedWeights, mapping_of


def _pair(net: model.MASt3R) -> tuple[torch.Tensor, ...]:
    torch.manual_seed(1)
    img1, img2 = torch.rand(1, 3, 32, 48) * 2 - 1, torch.rand(1, 3, 32, 48) * 2 - 1
    prompt = 0.1 * torch.randn_like(net.new_prompt(2))
    with torch.inference_mode():
        v1, v2 = net.pair(img1, img2, prompt=prompt)
    return v1.pts3d, v1.conf, v2.pts3d, v2.conf, v1.desc


def test_the_shared_network_is_one_module_over_one_buffer_and_computes_the_same(small_net: model.MASt3R) -> None:
    small_net.optimise_layout()  # DPT convs channels-last, as a loaded network's: the layout must survive packing
    assert any(not p.is_contiguous() for p in small_net.parameters())
    w = SharedWeights.from_network(small_net, share=False)
    net = w.network()
    assert net is w.network()  # every user of the process gets this module
    assert w.holds(net) and not w.holds(small_net)
    ptrs = [p.data_ptr() for p in net.parameters()]
    assert len(set(ptrs)) == len(ptrs)
    for (name, a), (_, b) in zip(small_net.named_parameters(), net.named_parameters(), strict=True):
        assert a.stride() == b.stride() and torch.equal(a, b), name
        assert not b.requires_grad
    # the DPT's alias entries (scratch.layer_rn.N = scratch.layerN+1_rn) stay one tensor
    sd = net.state_dict(keep_vars=True)
    aliased = [k for k in sd if ".scratch.layer_rn." in k]
    assert aliased and all(sd[k] is sd[k.replace("layer_rn.0", "layer1_rn").replace("layer_rn.1", "layer2_rn")
                                      .replace("layer_rn.2", "layer3_rn").replace("layer_rn.3", "layer4_rn")]
                           for k in aliased)
    for x, y in zip(_pair(small_net), _pair(net), strict=True):
        assert torch.equal(x, y)
    # another autocast setting is another module object over the same storage
    other = w.network(autocast=torch.bfloat16)
    assert other is not net and other.autocast_dtype == torch.bfloat16 and net.autocast_dtype is None
    assert [p.data_ptr() for p in other.parameters()] == ptrs


def _child(inbox, ready, go, out) -> None:
    weights = inbox.get(timeout=60)
    net = weights.network()
    first = next(net.parameters())
    before = float(first.reshape(-1)[0])
    mapping = mapping_of(first.data_ptr())
    ready.set()
    go.wait(60)
    out.put({"holds": weights.holds(net), "mapping": mapping, "before": before,
             "after": float(first.reshape(-1)[0])})


def test_a_worker_process_maps_the_parents_weights_instead_of_copying_them(small_net: model.MASt3R) -> None:
    """The weights are packed after the child started (it inherits no mapping) and sent pickled, as to a worker;
    the parent then writes into its buffer: the child reads the new value (a copy would not), and its parameters
    lie in the same shared segment (same inode) as the parent's."""
    ctx = mp.get_context("fork")  # quick to start; the weights still travel pickled, by file descriptor
    inbox, ready, go, out = ctx.Queue(), ctx.Event(), ctx.Event(), ctx.Queue()
    proc = ctx.Process(target=_child, args=(inbox, ready, go, out))
    proc.start()
    try:
        w = SharedWeights.from_network(small_net)
        parent_map = mapping_of(w.flat.data_ptr())
        if parent_map is None:
            pytest.skip("no /proc/self/maps on this system")
        assert parent_map["inode"] != 0  # a shared file, not the private heap
        inbox.put(w)
        assert ready.wait(60), "the child did not attach"
        first = next(w.network().parameters())
        first.reshape(-1)[0] = 123.0  # test-only write; nobody writes the weights in a run
        go.set()
        got = out.get(timeout=60)
    finally:
        proc.join(30)
        if proc.is_alive():
            proc.kill()
    assert got["holds"]
    assert got["mapping"]["inode"] == parent_map["inode"] and got["mapping"]["device"] == parent_map["device"]
    assert got["before"] != 123.0 and got["after"] == 123.0
