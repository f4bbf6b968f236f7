"""Stage-1 fine-tuning speed-ups that must not change the result: each distinct positive /
negative row through the tail once (train_stage1.step_descriptors) gives the loss and gradients
of one pass per row; glibc keeps freed memory (proteus_edge.core.allocator, allocation policy only)."""
from __future__ import annotations

import numpy as np
import torch

from proteus_edge.model.encode import SplitStage1
from proteus_edge.model.stage1 import Stage1Model
from proteus_edge.model.train_stage1 import step_descriptors


def test_deduplicated_step_matches_one_pass_per_row():
    torch.manual_seed(0)
    split = SplitStage1(Stage1Model("efficientnet_lite0", input_size=64).eval(), 1)
    # activations of the frozen part at 64 px: [N, C, 4, 4]
    acts = split.frozen_acts(torch.rand(12, 3, 64, 64)).half()
    anchors = split.frozen_acts(torch.rand(3, 3, 64, 64)).half()
    p_idx = np.array([4, 4, 7])
    n_idx = np.array([[1, 2], [2, 9], [1, 4]])       # repeats within and across anchors
    params = split.trainable_parameters()

    def loss_and_grads(fn):
        for p in params:
            p.grad = None
            p.requires_grad_(True)
        da, dp, dn = fn()
        loss = torch.relu(0.1 - (da * dp).sum(-1, keepdim=True) + (da.unsqueeze(1) * dn).sum(-1)).mean()
        loss = loss + (da * dp).sum() * 0.01          # keep every term's gradient non-zero
        loss.backward()
        return float(loss.detach()), [p.grad.clone() for p in params]

    def separate():
        da, _ = split.from_acts(anchors)
        dp, _ = split.from_acts(acts[p_idx])
        dn, _ = split.from_acts(acts[n_idx.reshape(-1)])
        return da, dp, dn.view(3, 2, -1)

    l_ref, g_ref = loss_and_grads(separate)
    l_new, g_new = loss_and_grads(lambda: step_descriptors(split, anchors, acts, p_idx, n_idx))
    assert abs(l_new - l_ref) <= 1e-6 * max(1.0, abs(l_ref))
    assert any(float(g.abs().max()) > 0 for g in g_ref)
    for a, b in zip(g_new, g_ref):
        assert torch.allclose(a, b, atol=1e-6, rtol=1e-4)
    for p in split.model.parameters():
        p.requires_grad_(False)


def test_keep_freed_memory_takes_effect_on_glibc():
    import platform
    from proteus_edge.core.allocator import keep_freed_memory

    if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        assert keep_freed_memory() is True
    else:
        assert keep_freed_memory() is False
