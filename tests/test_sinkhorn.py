import torch

from ds_registration.matching.sinkhorn import sinkhorn, sinkhorn_dense_log, squared_distances


def _problem(n=120, m=90, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 4, generator=g, dtype=torch.float64)
    y = torch.randn(m, 4, generator=g, dtype=torch.float64) + 0.3
    cost = squared_distances(x, y)
    a = torch.rand(n, generator=g, dtype=torch.float64) + 0.5
    b = torch.rand(m, generator=g, dtype=torch.float64) + 0.5
    return cost / cost.mean(), a / a.sum(), b / b.sum()


def test_marginals_met_at_convergence():
    cost, a, b = _problem()
    plan = sinkhorn(cost, 0.02, 2000, a, b).plan()
    assert torch.allclose(plan.sum(1), a, atol=1e-10)
    assert torch.allclose(plan.sum(0), b, atol=1e-12)


def test_agrees_with_dense_log_domain_every_iteration_count():
    cost, a, b = _problem()
    for iterations in (1, 3, 10):
        fast = sinkhorn(cost, 0.02, iterations, a, b).plan()
        dense = sinkhorn_dense_log(cost, 0.02, iterations, a, b)
        assert torch.allclose(fast, dense, rtol=1e-9, atol=1e-14)


def test_stable_at_very_low_temperature_in_float32():
    cost, a, b = _problem(300, 280)
    plan = sinkhorn(cost.float(), 1e-3, 10, a.float(), b.float())
    assert torch.isfinite(plan.plan()).all()
    assert torch.allclose(plan.plan().sum(0), b.float(), rtol=1e-3)
    rows = plan.row_stochastic()
    assert torch.allclose(rows.sum(1), torch.ones(300), atol=1e-5)


def test_readouts_match_dense_plan():
    cost, a, b = _problem()
    plan = sinkhorn(cost, 0.05, 5, a, b)
    dense = plan.plan()
    signal_y = torch.randn(cost.shape[1], 3, dtype=torch.float64)
    signal_x = torch.randn(cost.shape[0], 2, dtype=torch.float64)
    p = dense / dense.sum(1, keepdim=True)
    p_adj = (dense / dense.sum(0, keepdim=True)).T
    assert torch.allclose(plan.rows(signal_y), p @ signal_y)
    assert torch.allclose(plan.cols(signal_x), p_adj @ signal_x)
    assert torch.allclose(plan.row_stochastic(), p)
    assert torch.allclose(plan.col_stochastic(), p_adj)


def test_gradient_check():
    cost, a, b = _problem(12, 10)
    cost = cost.clone().requires_grad_(True)
    target = torch.randn(10, 2, dtype=torch.float64)

    def f(c):
        return sinkhorn(c, 0.1, 5, a, b).rows(target).square().sum()

    assert torch.autograd.gradcheck(f, (cost,), eps=1e-6, atol=1e-5)


def test_errors():
    import pytest

    cost, a, b = _problem()
    with pytest.raises(ValueError, match="epsilon"):
        sinkhorn(cost, 0.0, 3)
    with pytest.raises(ValueError, match="marginals"):
        sinkhorn(cost, 0.1, 3, a[:-1], b)


def test_candidate_assignment_spreads_points_that_share_a_nearest_vertex():
    from ds_registration.matching.shells import candidate_assignment

    # Two query points of equal area nearest to database point 0 (at 0.40 and 0.45; database at 0 and 1): nearest
    # neighbours pile both on 0 and leave 1 unclaimed; the transport sends the farther one to 1, the cheaper of
    # the two one-to-one assignments (0.16 + 0.3025 against 0.36 + 0.2025).
    queries, database = torch.tensor([0.40, 0.45], dtype=torch.float64), torch.tensor([0.0, 1.0], dtype=torch.float64)
    candidates = torch.tensor([[0, 1], [0, 1]])
    cost = (queries[:, None] - database[candidates]) ** 2
    assert cost.argmin(dim=1).tolist() == [0, 0]
    equal = torch.ones(2, dtype=torch.float64)
    assert candidate_assignment(cost, candidates, equal, equal).tolist() == [0, 1]
    # The database point's area is what it takes: with database point 0 three times as large as 1, both fit there.
    assert candidate_assignment(cost, candidates, equal, torch.tensor([3.0, 1.0], dtype=torch.float64)).tolist() == [0, 0]
