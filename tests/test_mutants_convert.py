"""Key mapping of official checkpoints, both formats, written out by hand (see docs/mutants.md)."""

import pytest
import torch

from tdmpc2.convert import convert_official, is_official


def t(v: float) -> torch.Tensor:
    """A distinct tensor per key, so that a value landing under another key shows."""
    return torch.full((2,), v)


def current_format() -> dict:
    return {
        "_encoder.state.0.weight": t(1), "_dynamics.0.weight": t(2), "_reward.1.bias": t(3),
        "_termination.0.weight": t(4), "_pi.2.weight": t(5), "_task_emb.weight": t(6),
        "_action_masks": torch.tensor([[1, 0]], dtype=torch.int64),
        "_Qs.params.0.weight": t(7), "_Qs.params.2.ln.bias": t(8),
        "_detach_Qs_params.0.weight": t(7), "_detach_Qs_params.2.ln.bias": t(8),
        "_target_Qs_params.0.weight": t(9), "_target_Qs_params.2.ln.bias": t(10),
        "log_std_min": torch.tensor(-10), "log_std_dif": torch.tensor(12),
        "__batch_size": torch.Size([]), "__device": "cpu",
    }


CURRENT_EXPECTED = {
    "encoder.0.weight": 1, "dynamics.0.weight": 2, "reward.1.bias": 3, "termination.0.weight": 4,
    "pi_net.2.weight": 5, "task_emb.weight": 6, "Qs.layers.0.weight": 7, "Qs.layers.2.ln.bias": 8,
    "target_Qs.layers.0.weight": 9, "target_Qs.layers.2.ln.bias": 10,
}


@pytest.mark.parametrize("wrapped", [True, False])
def test_current_format_maps_every_key(wrapped):
    """{"model": state} and a bare state; detached Q copies, int log-std buffers and non-tensor entries dropped;
    the action masks become float."""
    state = current_format()
    out = convert_official({"model": state} if wrapped else state)
    assert set(out) == {*CURRENT_EXPECTED, "action_masks"}
    for key, v in CURRENT_EXPECTED.items():
        assert torch.equal(out[key], t(v)), key
    assert out["action_masks"].dtype == torch.float32
    assert out["action_masks"].tolist() == [[1.0, 0.0]]


def test_pixel_encoder_and_dotted_target_names():
    out = convert_official({"_encoder.rgb.3.weight": t(1), "_Qs.params.1.weight": t(2),
                            "_target_Qs.params.1.weight": t(3)})
    assert set(out) == {"encoder.3.weight", "Qs.layers.1.weight", "target_Qs.layers.1.weight"}
    assert [out[k][0].item() for k in sorted(out)] == [2.0, 1.0, 3.0]


def test_old_flat_format_index_is_layer_times_four_plus_name():
    """N -> layer N // 4, name (weight, bias, ln.weight, ln.bias)[N % 4], for the online and the target Qs."""
    names = ("weight", "bias", "ln.weight", "ln.bias")
    state = {f"_Qs.params.{n}": t(n) for n in range(10)}
    state.update({f"_target_Qs.params.{n}": t(100 + n) for n in range(10)})
    out = convert_official({"model": state})
    expected = {}
    for n in range(10):
        expected[f"Qs.layers.{n // 4}.{names[n % 4]}"] = n
        expected[f"target_Qs.layers.{n // 4}.{names[n % 4]}"] = 100 + n
    assert set(out) == set(expected)
    for key, v in expected.items():
        assert torch.equal(out[key], t(v)), key


def test_missing_target_qs_start_from_copies_of_the_online_qs():
    out = convert_official({"_encoder.state.0.weight": t(1), "_Qs.params.0.weight": t(2), "_Qs.params.1": t(3)})
    assert set(out) == {"encoder.0.weight", "Qs.layers.0.weight", "Qs.layers.0.bias", "target_Qs.layers.0.weight",
                        "target_Qs.layers.0.bias"}
    assert torch.equal(out["target_Qs.layers.0.weight"], t(2)) and torch.equal(out["target_Qs.layers.0.bias"], t(3))
    # copies, not the same storage: a soft update of the target must not move the online weights
    assert out["target_Qs.layers.0.weight"].data_ptr() != out["Qs.layers.0.weight"].data_ptr()


def test_is_official_looks_for_the_encoder_or_q_prefix():
    assert is_official({"_encoder.state.0.weight": t(1)}) and is_official({"_Qs.params.0": t(1)})
    assert not is_official({"encoder.0.weight": t(1), 0: t(2)})
    assert not is_official({"_dynamics.0.weight": t(1)})


def test_refusals_name_the_problem():
    msg = "not a tdmpc2 checkpoint: expected our format or an official {'model': state_dict}"
    for bad in ([1, 2], {"model": [1]}, {"model": {"encoder.0.weight": t(1)}}):
        with pytest.raises(ValueError) as e:
            convert_official(bad)
        assert str(e.value) == msg
    with pytest.raises(ValueError) as e:
        convert_official({"_encoder.state.0.weight": t(1), "_value.0.weight": t(2)})
    assert str(e.value) == "unrecognised key in official checkpoint: _value.0.weight"
