"""The toy GR-RL pipeline: each stage must improve on plain BC for real."""
import pytest

from recipes.toy_pipeline import main


def test_filter_and_steering_beat_plain_bc():
    results = main(["--seed", "0"])
    assert 0.45 < results["demo_success"] < 0.75
    assert results["filter_accuracy"] > 0.9
    assert results["bc_filtered"] > results["bc_all"] + 0.2
    assert results["bc_all_steered"] > results["bc_all"] + 0.2


@pytest.mark.parametrize("argv, message", [
    (["--demos", "0"], "--demos must be >= 1, got 0"),
    (["--hidden", "0"], "--hidden must be >= 1, got 0"),
    (["--bc-steps", "-5"], "--bc-steps must be >= 0, got -5"),
    (["--critic-steps", "-1"], "--critic-steps must be >= 0, got -1"),
    (["--steer-steps", "-1"], "--steer-steps must be >= 0, got -1"),
    (["--wrong", "1"], "--wrong must be in [0, 1), got 1.0"),
])
def test_bad_flags_are_usage_errors_naming_the_flag(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2 and message in capsys.readouterr().err


def test_a_filter_that_keeps_no_demo_is_a_clear_error(capsys):
    # an untrained critic reads progress ~0 everywhere: nothing is kept (filtered BC crashed in torch.randint)
    with pytest.raises(SystemExit) as exit_:
        main(["--demos", "2", "--bc-steps", "0", "--critic-steps", "0", "--steer-steps", "0"])
    assert exit_.value.code == 2 and "the progress filter kept none of the 2 demos" in capsys.readouterr().err
