import math

import torch
from torch import nn

from vidman.models.init import init_linears_


def test_init_linears_gives_every_linear_xavier_weights_and_zero_bias_and_leaves_other_layers():
    torch.manual_seed(0)
    m = nn.Sequential(nn.Linear(8, 16), nn.Sequential(nn.Conv2d(3, 4, 3), nn.Linear(16, 4, bias=False)))
    conv = m[1][0].weight.detach().clone()
    with torch.no_grad():
        m[0].bias.fill_(1.0)
    init_linears_(m)
    assert torch.equal(m[0].bias, torch.zeros(16))
    for lin in (m[0], m[1][1]):
        bound = math.sqrt(6.0 / (lin.in_features + lin.out_features))  # Xavier-uniform's limit
        assert lin.weight.abs().max() <= bound and lin.weight.abs().max() > bound / 2
    assert torch.equal(m[1][0].weight, conv)
    torch.manual_seed(0)
    again = nn.Sequential(nn.Linear(8, 16), nn.Sequential(nn.Conv2d(3, 4, 3), nn.Linear(16, 4, bias=False)))
    init_linears_(again)
    assert torch.equal(again[0].weight, m[0].weight)  # seeded alike, drawn alike
