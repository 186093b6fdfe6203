import json

import numpy as np
import pytest
import torch

from perception.tcn import LastStepTcn, Tcn, TcnConfig, count_parameters, inference_copy


def _randomised(cfg=None, seed=0):
    torch.manual_seed(seed)
    model = Tcn(cfg or TcnConfig())
    with torch.no_grad():  # move away from the tiny init so every layer matters
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    return model.eval()


def test_forward_shapes_and_size():
    model = Tcn()
    assert model(torch.zeros(5, 66, 3)).shape == (5, 7)
    assert model(torch.zeros(1, 20, 3)).shape == (1, 7)
    assert model.features(torch.zeros(2, 66, 3)).shape == (2, 64, 66)
    assert 30_000 < count_parameters(model) < 70_000
    with pytest.raises(ValueError, match=r"\(N, T, 3\)"):
        model(torch.zeros(5, 3, 66, 1))
    with pytest.raises(ValueError, match=r"\(N, T, 3\)"):
        model(torch.zeros(5, 66, 4))


def test_weight_norm_and_chomp_only_where_padding():
    model = Tcn(TcnConfig(kernel_size=1, channels=[8, 8], dilations=[1, 1]))
    assert not any(type(m).__name__ == "Chomp1d" for m in model.modules())
    model = Tcn()
    convs = [m for m in model.modules() if type(m).__name__ == "ParametrizedConv1d"]
    assert len(convs) == 6
    assert all(hasattr(c.parametrizations, "weight") for c in convs)


def test_causal_output_at_t_ignores_later_inputs():
    model = _randomised()
    x = torch.randn(3, 66, 3) * 50
    feats = model.features(x)
    t = 30
    y = x.clone()
    y[:, t + 1:, :] = torch.randn(3, 66 - t - 1, 3) * 500
    feats2 = model.features(y)
    torch.testing.assert_close(feats[:, :, : t + 1], feats2[:, :, : t + 1])
    assert not torch.allclose(feats[:, :, t + 1:], feats2[:, :, t + 1:])


def test_last_step_depends_on_receptive_field_only():
    cfg = TcnConfig()
    assert cfg.receptive_field == 43
    model = _randomised(cfg)
    x = torch.randn(2, 66, 3) * 50
    y = x.clone()
    y[:, : 66 - 43] = 1000.0
    torch.testing.assert_close(model(x), model(y))
    z = x.clone()
    z[:, 66 - 43] += 1000.0
    assert not torch.allclose(model(x), model(z))


@pytest.mark.parametrize("cfg", [TcnConfig(), TcnConfig(length=30),
                                 TcnConfig(channels=[8, 8, 16, 16], dilations=[1, 2, 4, 8],
                                           kernel_size=3, length=50, normalize=True,
                                           channel_mean=[1.0, 2.0, 3.0],
                                           channel_std=[10.0, 20.0, 5.0])])
def test_last_step_engine_equals_full_network(cfg):
    model = _randomised(cfg)
    fast = LastStepTcn(model)
    plain = inference_copy(model)
    x = torch.randn(17, cfg.length, 3) * 80
    with torch.no_grad():
        ref = model(x)
        torch.testing.assert_close(plain(x), ref, rtol=1e-4, atol=1e-3)
        torch.testing.assert_close(fast(x), ref, rtol=1e-4, atol=1e-3)
    with pytest.raises(ValueError, match="LastStepTcn input"):
        fast(torch.zeros(1, cfg.length + 1, 3))


def test_config_json_round_trip_and_errors(tmp_path):
    cfg = TcnConfig(dropout=0.1, normalize=True, channel_mean=[1.0, 2.0, 3.0])
    cfg.save(tmp_path / "c.json")
    assert TcnConfig.load(tmp_path / "c.json") == cfg
    with pytest.raises(ValueError, match="dilations"):
        TcnConfig(channels=[16, 32], dilations=[1, 2, 4])
    with pytest.raises(ValueError, match="dropout"):
        TcnConfig(dropout=1.5)
    (tmp_path / "bad.json").write_text('{"channels": [16], "colour": 3}')
    with pytest.raises(ValueError, match=r"bad\.json: unknown TcnConfig key\(s\) \['colour'\]"):
        TcnConfig.load(tmp_path / "bad.json")
    (tmp_path / "broken.json").write_text('{"channels": \n [16,')
    with pytest.raises(ValueError, match=r"broken\.json:2: invalid JSON"):
        TcnConfig.load(tmp_path / "broken.json")


def test_config_fields_that_size_the_network_have_upper_bounds(tmp_path):
    """channels [16, 400000, 64] or kernel_size 2000000 in a config.json asked for GBs."""
    from perception import tcn

    for field, value, why in (("channels", [16, 400000, 64], r"at most 16 blocks of at most "
                                                              r"1024 channels"),
                              ("channels", [16] * 17, "at most 16 blocks"),
                              ("dilations", [1, 2, 5000], "at most 1024"),
                              ("kernel_size", 2000000, r"must lie in 1\.\.64"),
                              ("length", 100000, r"must lie in 1\.\.1024"),
                              ("n_classes", 1001, "at most 101"),
                              ("in_channels", 5000, r"must lie in 1\.\.1024")):
        (tmp_path / "c.json").write_text(json.dumps({field: value}))
        with pytest.raises(ValueError, match=rf"c\.json: TcnConfig\.{field} = .*{why}"):
            TcnConfig.load(tmp_path / "c.json")
    # Each within its bound, together too many parameters (~130 M).
    with pytest.raises(ValueError, match=r"channels = .*130112519 parameters, over the "
                                         r"20000000 of perception\.tcn\.MAX_PARAMETERS"):
        TcnConfig(channels=[1024] * 16, dilations=[1] * 16)
    for cfg in (TcnConfig(), TcnConfig(channels=[8, 12], dilations=[1, 3], kernel_size=1,
                                       n_classes=3)):
        assert cfg.parameter_count == count_parameters(Tcn(cfg)) <= tcn.MAX_PARAMETERS


def test_inference_copy_leaves_the_original_trainable():
    model = _randomised()
    before = [p.clone() for p in model.parameters()]
    copy = inference_copy(model)
    assert all(not p.requires_grad for p in copy.parameters())
    assert all(p.requires_grad for p in model.parameters())
    for a, b in zip(before, model.parameters(), strict=True):
        assert torch.equal(a, b)
    x = torch.randn(2, 66, 3)
    with torch.no_grad():
        np.testing.assert_allclose(copy(x).numpy(), model(x).numpy(), rtol=1e-4, atol=1e-4)
