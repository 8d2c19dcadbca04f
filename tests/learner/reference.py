"""An independent, conv-based implementation of the SPEC §6 losses, to check the GEMM one."""

import torch
import torch.nn.functional as F

from aec_dist.learner.networks import SLOPE, AECNet


def conv_autoencoder_loss(ae, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """images (B, C, 32, 32) in [-1, 1] -> (codes (B, code, 7, 7), MSE over all patches)."""
    c = images.shape[1]
    w1 = ae.enc1.weight.reshape(-1, c, 8, 8)
    h = F.leaky_relu(F.conv2d(images, w1, ae.enc1.bias, stride=4), SLOPE)
    code = F.leaky_relu(F.conv2d(h, ae.enc2.weight[:, :, None, None], ae.enc2.bias), SLOPE)
    recon = F.conv2d(code, ae.dec.weight[:, :, None, None], ae.dec.bias)  # (B, C*64, 7, 7)
    target = F.unfold(images, 8, stride=4)  # (B, C*64, 49), same (C, 8, 8) order
    return code, F.mse_loss(recon.flatten(2), target)


def reference_total_loss(net: AECNet, batch) -> torch.Tensor:
    x = torch.from_numpy(batch["magno"]).float() / 127.5 - 1
    codes, total = {}, 0.0
    for pathway, channels in (("parvo", slice(6, 12)), ("magno", slice(0, 12))):
        losses = []
        for s, scale in enumerate(("fine", "coarse")):
            code, loss = conv_autoencoder_loss(net.ae[f"{pathway}_{scale}"], x[:, s, channels])
            codes.setdefault(pathway, []).append(code.detach())
            losses.append(loss)
        total = total + (losses[0] + losses[1]) / 2
    actions, rewards = torch.from_numpy(batch["actions"]), torch.from_numpy(batch["rewards"])
    for i, (joint, pathway) in enumerate((("pan", "magno"), ("tilt", "magno"), ("vergence", "parvo"))):
        critic = net.critic[joint]
        feats = [F.max_pool2d(F.leaky_relu(conv(c), SLOPE), 2).flatten(1) for conv, c in zip(critic.conv, codes[pathway])]
        q = critic.fc2(F.leaky_relu(critic.fc1(torch.cat(feats, 1)), SLOPE))
        total = total + F.huber_loss(q.gather(1, actions[:, i:i + 1]).squeeze(1), rewards[:, i])
    return total
