"""Training under bf16 autocast keeps the coordinates in fp32 where they enter the network, as inference does."""

import torch

from model.network import CorrMamba, CorrMambaConfig


def test_embedding_is_fp32_under_bf16_autocast():
    torch.manual_seed(0)
    model = CorrMamba(CorrMambaConfig(width=32, layers=1, clusters=16)).train()
    x = torch.randn(1, 64, 4) * 0.5
    seen = []
    layer = model.layers[0]
    layer.embed.register_forward_hook(lambda mod, args, out: seen.append((args[0].dtype, out.dtype)))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        model(x, torch.rand(1, 64, 3))
    assert seen == [(torch.float32, torch.float32)]
