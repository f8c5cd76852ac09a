"""Checks shared by the DDP tests: two processes' step equals one process's step."""

import socket

import torch


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def assert_same_weights(got: dict, ref: dict, lr: float) -> None:
    """Two state dicts made by the same Adam step from the same state agree to rounding.

    Adam divides every gradient element by its own magnitude, so rounding noise in an
    element whose gradient is ~0 can flip its update sign (a change of up to 2 lr):
    parameters must agree to 1 % of lr except for a 1e-3 share of elements, and
    everywhere within 2 lr; BN statistics (of the synchronised batches) closely; integer
    buffers exactly.
    """
    off = total = 0
    for name, r in ref.items():
        g = got[name]
        if not r.is_floating_point():
            assert torch.equal(g, r), name
        elif "running" in name:
            assert torch.allclose(g, r, rtol=1e-4, atol=1e-5), name
        else:
            diff = (g - r).abs()
            assert float(diff.max()) <= 2.1 * lr, name
            off += int((diff > 0.01 * lr).sum())
            total += diff.numel()
    assert off <= 1e-3 * total, (off, total)


def assert_same_adam_moments(got: dict, ref: dict) -> None:
    """Adam's gradient moments in two optimiser state dicts agree to 1e-3 relative."""
    for p, state in ref["state"].items():
        for key in ("exp_avg", "exp_avg_sq"):
            g, r = got["state"][p][key], state[key]
            assert float((g - r).norm()) <= 1e-3 * float(r.norm()) + 1e-12, (p, key)
