import pytest

from vidman.cli import build_parser


@pytest.mark.parametrize("cmd", ["pretrain", "finetune"])
@pytest.mark.parametrize("flag, value", [("--steps", "0"), ("--batch-size", "0"), ("--steps", "-5"), ("--ckpt-every", "0")])
def test_zero_and_negative_counts_are_errors_and_unset_is_none(cmd, flag, value, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args([cmd, "--data", "d", "--out", "o", flag, value])
    assert f"argument {flag}: must be a positive integer" in capsys.readouterr().err
    a = build_parser().parse_args([cmd, "--data", "d", "--out", "o"])
    assert a.steps is None and a.batch_size is None
