"""The U-Net matches the reference architecture (Chi et al.'s ConditionalUnet1D)."""

import torch

from policies.diffusion.unet import ConditionalUnet1D, n_parameters

# Measured by instantiating real-stanford/diffusion_policy's ConditionalUnet1D (commit 5ba07ac)
# with input_dim=7, global_cond_dim=46, diffusion_step_embed_dim=256, down_dims=[256,512,1024],
# kernel_size=5, n_groups=8, cond_predict_scale=True; with the weights mapped across, both
# networks gave identical outputs (max abs difference 0.0).
REFERENCE_PARAMETERS = 65_878_279


def expected_count(da: int, gc: int, emb: int, dims: list[int], k: int) -> int:
    """Closed-form parameter count of the reference ConditionalUnet1D (FiLM scale + bias)."""
    cond = emb + gc
    conv = lambda i, o, kk: i * o * kk + o  # noqa: E731
    gn = lambda c: 2 * c  # noqa: E731

    def res(i: int, o: int) -> int:
        skip = conv(i, o, 1) if i != o else 0
        return conv(i, o, k) + gn(o) + conv(o, o, k) + gn(o) + cond * 2 * o + 2 * o + skip

    n = emb * 4 * emb + 4 * emb + 4 * emb * emb + emb  # step-embedding MLP
    ins = [da, *dims]
    for j, (i, o) in enumerate(zip(ins[:-1], ins[1:])):
        n += res(i, o) + res(o, o) + (conv(o, o, 3) if j < len(dims) - 1 else 0)
    n += 2 * res(dims[-1], dims[-1])
    for i, o in reversed(list(zip(ins[1:-1], ins[2:]))):
        n += res(2 * o, i) + res(i, i) + conv(i, i, 4)  # ConvTranspose1d(i, i, 4) has i*i*4 + i
    return n + conv(dims[0], dims[0], k) + gn(dims[0]) + conv(dims[0], da, 1)


def test_parameter_count_equals_reference():
    net = ConditionalUnet1D(7, 2 * 23, 256, (256, 512, 1024), kernel_size=5, n_groups=8)
    assert n_parameters(net) == REFERENCE_PARAMETERS
    assert expected_count(7, 46, 256, [256, 512, 1024], 5) == REFERENCE_PARAMETERS


def test_formula_matches_other_sizes():
    for dims, emb in (((16, 32), 16), ((64, 128, 256), 64)):
        net = ConditionalUnet1D(7, 38, emb, dims)
        assert n_parameters(net) == expected_count(7, 38, emb, list(dims), 5)


def test_shapes():
    net = ConditionalUnet1D(7, 10, 16, (16, 32))
    out = net(torch.randn(3, 16, 7), torch.tensor([0, 5, 99]), torch.randn(3, 10))
    assert out.shape == (3, 16, 7)
