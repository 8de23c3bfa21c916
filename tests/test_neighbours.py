"""The two neighbour searches of the torch model: brute force (GPUs) and the runtime's kd-tree (CPU training)."""

from __future__ import annotations

import numpy as np
import torch

from snowlo.model import HostKnn, ModelConfig, TorchKnn
from snowlo.model.train import TrainConfig, start_run


def test_kd_tree_and_brute_force_find_the_same_neighbours_in_order():
    rng = np.random.default_rng(5)
    ref = torch.from_numpy(rng.uniform(-20, 20, (2, 3000, 3)).astype(np.float32))
    query = torch.from_numpy(rng.uniform(-20, 20, (2, 700, 3)).astype(np.float32))
    brute, tree = TorchKnn(chunk=256)(ref, query, 16), HostKnn()(ref, query, 16)
    assert tree.dtype == torch.int64 and tree.shape == (2, 700, 16)
    assert torch.equal(brute, tree)
    # a literal check of one query: its 16 smallest distances, nearest first
    d = ((ref[1] - query[1, 123]) ** 2).sum(-1).numpy()
    assert np.array_equal(tree[1, 123].numpy(), np.argsort(d, kind="stable")[:16])


def test_kd_tree_search_takes_bfloat16_points_as_autocast_hands_them_over():
    rng = np.random.default_rng(6)
    ref = torch.from_numpy(rng.uniform(-20, 20, (1, 500, 3)).astype(np.float32))
    query = ref[:, :50].to(torch.bfloat16)
    idx = HostKnn()(ref, query, 4)
    assert torch.equal(idx, TorchKnn()(ref, query.float(), 4))


def test_training_on_a_cpu_searches_with_the_kd_tree():
    run = start_run(None, ModelConfig.small(), TrainConfig(workers=0), None, None)
    assert isinstance(run.model.neighbour_search, HostKnn)


def test_kd_tree_search_answers_lost_queries_with_an_index_in_range():
    # a diverged forward warps points to NaN or to 1e38 (float32 distances overflow, and the kd-tree answers
    # an index past the end): they get index 0, so that the step fails in the solve and is skipped
    rng = np.random.default_rng(7)
    ref = torch.from_numpy(rng.uniform(-20, 20, (1, 200, 3)).astype(np.float32))
    query = ref[:, :6].clone()
    query[0, 1, 0], query[0, 3] = float("nan"), 1e38
    idx = HostKnn()(ref, query, 3)
    assert idx[0, [1, 3]].eq(0).all()
    assert idx.min() >= 0 and idx.max() < 200
    assert torch.equal(idx[0, [0, 2, 4, 5], 0], torch.tensor([0, 2, 4, 5]))  # the others find themselves first
