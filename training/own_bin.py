"""
The DNCE critic's last layer and its own-bin logits, with a backward written by hand.

The critic loss of DNCE (Alg. 1, Eq. 3) needs, for row i, only bin H_i of its sa
representation and that bin of every goal's: ``logits[i, j] = sa_i[H_i] . g_j[H_i]``. Rows
grouped by bin, that is per bin k one GEMM for the sa head's d outputs of bin k's rows and
one for their products with every goal's bin k: 1/h of the sa head's dense work.

Autograd would differentiate the per-bin slices by concatenating full-size gradients (a
few MB per update, more than the small GEMMs cost on a CPU) and would hand back transposed
weight gradients; here every bin's gradient is written once, in place.

Layout (``training.engine``): the encoders' stacked weights are (members, in, out), members
0..K-1 the K seeds' sa heads and K..2K-1 their goal heads, so every weight gradient is a
plain GEMM output.
"""
from __future__ import annotations

import torch


def _blocks(bins: torch.Tensor, bin_count: int) -> tuple[torch.Tensor, list]:
    """Rows sorted by bin (stable), and (bin, first row, end row) of each non-empty bin."""
    order = torch.argsort(bins, stable=True)
    blocks, start = [], 0
    for k, n in enumerate(torch.bincount(bins, minlength=bin_count).tolist()):
        if n:
            blocks.append((k, start, start + n))
        start += n
    return order, blocks


class OwnBinHead(torch.autograd.Function):
    """(hidden, weight, bias, bins) -> (own-bin logits (K, B, B), goal heads (K, B, h*d))."""

    @staticmethod
    def forward(ctx, hidden, weight, bias, bins, repr_dim: int):
        k, batch = bins.shape
        g = torch.baddbmm(bias[k:, None, :], hidden[k:], weight[k:])
        goals = g.unflatten(-1, (-1, repr_dim))
        logits = hidden.new_empty(k, batch, batch)
        plans, rows_sorted, sa_sorted = [], [], []
        for m in range(k):
            order, blocks = _blocks(bins[m], goals.shape[2])
            rows = hidden[m][order]
            sa = hidden.new_empty(batch, repr_dim)
            own = hidden.new_empty(batch, batch)
            for b, start, end in blocks:
                cols = slice(b * repr_dim, (b + 1) * repr_dim)
                torch.addmm(bias[m, cols], rows[start:end], weight[m][:, cols],
                            out=sa[start:end])
                torch.mm(sa[start:end], goals[m, :, b].T, out=own[start:end])
            logits[m][order] = own
            plans.append((order, blocks))
            rows_sorted.append(rows)
            sa_sorted.append(sa)
        ctx.plans, ctx.repr_dim = plans, repr_dim
        ctx.save_for_backward(hidden, weight, goals, torch.stack(rows_sorted),
                              torch.stack(sa_sorted))
        ctx.mark_non_differentiable(g)
        return logits, g

    @staticmethod
    def backward(ctx, d_logits, _d_g):
        hidden, weight, goals, rows_sorted, sa_sorted = ctx.saved_tensors
        d = ctx.repr_dim
        k = len(ctx.plans)
        # Every row is in one block and every goal head is written whole: only the columns of
        # bins that no row holds get no gradient, and only they are zeroed.
        d_hidden = torch.empty_like(hidden)
        d_weight = torch.empty_like(weight)
        d_bias = weight.new_empty(weight.shape[0], weight.shape[2])
        bins_total = goals.shape[2]
        for m, (order, blocks) in enumerate(ctx.plans):
            d_own = d_logits[m][order]
            d_goals = torch.empty_like(goals[m])
            d_rows = torch.empty_like(rows_sorted[m])
            rows, sa = rows_sorted[m], sa_sorted[m]
            held = {b for b, _, _ in blocks}
            for b in set(range(bins_total)) - held:
                cols = slice(b * d, (b + 1) * d)
                d_weight[m][:, cols] = 0
                d_bias[m, cols] = 0
                d_goals[:, b] = 0
            for b, start, end in blocks:
                cols = slice(b * d, (b + 1) * d)
                d_sa = d_own[start:end] @ goals[m, :, b]
                torch.mm(d_own[start:end].T, sa[start:end], out=d_goals[:, b])
                torch.mm(rows[start:end].T, d_sa, out=d_weight[m][:, cols])
                torch.sum(d_sa, 0, out=d_bias[m, cols])
                torch.mm(d_sa, weight[m][:, cols].T, out=d_rows[start:end])
            d_hidden[m][order] = d_rows
            d_g = d_goals.flatten(1)
            torch.mm(hidden[k + m].T, d_g, out=d_weight[k + m])
            torch.sum(d_g, 0, out=d_bias[k + m])
            torch.mm(d_g, weight[k + m].T, out=d_hidden[k + m])
        return d_hidden, d_weight, d_bias, None, None


def own_bin_head(hidden: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                 bins: torch.Tensor, repr_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """
    Own-bin logits (K, B, B) and the goal heads' outputs (K, B, h*d), rows grouped by bin.

    ``hidden`` (2K, B, width) is the encoders' last hidden layer, ``weight`` (2K, width, h*d)
    and ``bias`` (2K, h*d) their last layers (sa heads first), ``bins`` (K, B) each row's
    bin. The goal outputs carry no gradient (the loss reaches the goal heads through the
    logits); equal to the dense ``DistributionalCritic.own_bin_logits`` up to rounding.
    """
    return OwnBinHead.apply(hidden, weight, bias, bins, repr_dim)
