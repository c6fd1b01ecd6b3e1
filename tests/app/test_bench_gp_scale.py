"""The opt-in bench item "GP at scale" (app.bench_gp_scale) on tiny sizes: its rows, the
Kronecker path on the grid and the dense one beside it, the sparse GP on scattered data."""

from __future__ import annotations

from ptsf_torch.app.bench_gp_scale import gp_scale_item


def test_gp_scale_item_rows():
    res = gp_scale_item(
        {
            "grid_sizes": [16],
            "dense_sizes": [16],
            "fit_iterations": 2,
            "dense_iterations": 2,
            "sparse_sizes": [200],
            "inducing_points": 8,
            "fit_points": 100,
            "sparse_iterations": 1,
            "query_repeats": 1,
        }
    )
    (kron,), (dense,), (sparse,) = res["kronecker_fit"], res["dense_fit"], res["sgpr"]
    assert kron["path"] == "kronecker" and dense["path"].startswith("dense")
    # the same arithmetic up to round-off: equal losses after the same steps
    assert abs(kron["final_loss"] - dense["final_loss"]) <= 1e-8 * abs(dense["final_loss"])
    assert sparse["inducing_points"] == 8 and sparse["num_points"] == 200
    assert sparse["fit_points"] == 100 and sparse["iterations"] == 1
    assert sparse["total_s"] >= sparse["fit_s"] > 0
    for row in (kron, dense, sparse):
        assert row["posterior_step"]["mean_and_variance_s"] > 0
