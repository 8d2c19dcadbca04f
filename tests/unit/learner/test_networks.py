"""SPEC §6 shapes and parameter counts; the GEMM autoencoder is the conv one."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from aec_dist.learner.networks import SLOPE, AECNet, init_weights
from aec_dist.learner.update import autoencode


def count(module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_parameter_counts_match_spec():
    net = AECNet()
    assert net.n_params == 1_124_507
    # parvo: conv 96 8x8 on 6 ch, conv 24 1x1, conv 384 1x1; magno: 192, 48, 768 on 12 ch
    assert count(net.ae["parvo_fine"]) == (6 * 64 * 96 + 96) + (96 * 24 + 24) + (24 * 384 + 384)
    assert count(net.ae["magno_coarse"]) == (12 * 64 * 192 + 192) + (192 * 48 + 48) + (48 * 768 + 768)
    # critic: per scale conv 2x2 (64 or 32 filters) -> pool -> 3x3; FC 200; FC 9
    assert count(net.critic["pan"]) == 2 * (48 * 4 * 64 + 64) + (2 * 64 * 9 * 200 + 200) + (200 * 9 + 9)
    assert count(net.critic["vergence"]) == 2 * (24 * 4 * 32 + 32) + (2 * 32 * 9 * 200 + 200) + (200 * 9 + 9)
    assert count(net.ae) == net.n_ae_params
    # the Adam groups split the flat vector: autoencoders first, then critics
    assert [n for n, _ in net.layout][: len(list(net.ae.parameters()))] == [
        "ae." + n for n, _ in net.ae.named_parameters()]


@pytest.mark.parametrize("impl", ["fused", "autograd"])
def test_patch_autoencoder_equals_conv_formulation(impl):
    """SPEC §6 as written, convs on the images: conv 8x8 stride 4, 1x1 convs, and the MSE
    against every 8x8 patch (F.unfold, the same (C, 8, 8) order)."""
    net, _ = init_weights(0)
    magno = torch.randint(0, 256, (3, 2, 12, 32, 32), dtype=torch.uint8)
    codes, losses = autoencode(net, magno, impl)
    x = magno.float() / 127.5 - 1
    for pathway, channels in (("parvo", slice(6, 12)), ("magno", slice(0, 12))):
        for s, scale in enumerate(("fine", "coarse")):
            ae, images = net.ae[f"{pathway}_{scale}"], x[:, s, channels]
            w1 = ae.enc1.weight.reshape(-1, images.shape[1], 8, 8)
            hidden = F.leaky_relu(F.conv2d(images, w1, ae.enc1.bias, stride=4), SLOPE)
            ref_code = F.leaky_relu(F.conv2d(hidden, ae.enc2.weight[:, :, None, None], ae.enc2.bias), SLOPE)
            recon = F.conv2d(ref_code, ae.dec.weight[:, :, None, None], ae.dec.bias)  # (B, C*64, 7, 7)
            ref_loss = F.mse_loss(recon.flatten(2), F.unfold(images, 8, stride=4))
            assert codes[pathway][s].shape == (3, 49, ref_code.shape[1])
            got = codes[pathway][s].reshape(3, 7, 7, -1).permute(0, 3, 1, 2)
            torch.testing.assert_close(got, ref_code, rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(losses[f"{pathway}_{scale}"].mean(), ref_loss, rtol=1e-5, atol=1e-6)
    assert codes["parvo"][0].shape[-1] == 24 and codes["magno"][0].shape[-1] == 48


def test_critic_output_and_weights_container():
    net, weights = init_weights(5)
    assert weights.version == 0 and weights.flat.dtype == np.float32 and weights.flat.shape == (net.n_params,)
    codes = [torch.randn(4, 49, 48), torch.randn(4, 49, 48)]
    assert net.critic["tilt"](codes).shape == (4, 9)
    other = AECNet()
    other.set_flat(weights.flat)
    np.testing.assert_array_equal(other.get_flat(), weights.flat)
    assert not np.array_equal(init_weights(6)[1].flat, weights.flat)
    np.testing.assert_array_equal(init_weights(5)[1].flat, weights.flat)
