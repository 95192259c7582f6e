"""The one config surface: [train], [env] (passed to make_env), [model.<scheme>], extends."""

import pytest

from qmarl.config import TrainConfig, apply_overrides, dump_toml, load_config
from qmarl.errors import ConfigError
from qmarl.models.schemes import SCHEMES, get_scheme


def test_paper_toml_states_table_ii_and_switches_every_option_off():
    cfg = load_config("configs/paper.toml")
    assert cfg.env["n_amrs"] == 6 and cfg.env["episode_rounds"] == 30
    assert (cfg.env["w_d"], cfg.env["w_b"], cfg.env["w_W"]) == (0.1, 1.0, 10.0)
    assert cfg.env["precisions"] == [0.619, 0.958, 0.971]
    assert (cfg.advantage, cfg.credit, cfg.epochs, cfg.envs) == ("td", "shared", 1, 1)
    assert cfg.entropy_coef == cfg.clip_ratio == cfg.max_grad_norm == 0.0
    assert cfg.reward_scale == 1.0 and not cfg.normalize_advantage
    assert cfg.model_options() == {
        "beta_actor": 3.0,
        "beta_critic": 35.0,
        "n_rotations": 54,
        "readout": "paper",
        "wiring": "natural",
        "noise": "none",  # "we assume that quantum noise is negligible"
        "shots": 0,  # exact expectations
        "prior": "none",  # the actor alone
        "prior_weight": 0.0,
        "input_weights": False,  # the named options of the quantum actor, off
        "output_weights": False,
        "reupload": 1,
    }
    # the paper's values are also the code's defaults
    default = TrainConfig()
    assert cfg.teacher == "none"  # the learner alone, no planner to copy
    for key in (
        "advantage",
        "credit",
        "epochs",
        "entropy_coef",
        "reward_scale",
        "gamma",
        "teacher",
    ):
        assert getattr(default, key) == getattr(cfg, key), key


@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_every_scheme_file_loads_and_records_itself(tmp_path, scheme):
    cfg = load_config(f"configs/{scheme}.toml")
    assert cfg.scheme == scheme
    again = tmp_path / "config.toml"
    again.write_text(dump_toml(cfg))
    back = load_config(again)
    model = {scheme: cfg.model_options()}
    if cfg.teacher != "none":  # the teacher's options are recorded beside the scheme's
        model[cfg.teacher] = get_scheme(cfg.teacher).resolve(cfg.model.get(cfg.teacher, {}))
    assert back == cfg.__class__(**(vars(cfg) | {"model": model}))


def test_another_schemes_option_is_set_and_recorded(tmp_path):
    cfg = apply_overrides(
        load_config("configs/proposed.toml"),
        ['model.planner.base="rule_tuned"', "model.prior_weight=2.0"],
    )
    assert cfg.model["planner"]["base"] == "rule_tuned"
    assert cfg.model["proposed"]["prior_weight"] == 2.0
    again = tmp_path / "config.toml"
    again.write_text(dump_toml(cfg))
    assert load_config(again).model["planner"]["base"] == "rule_tuned"
    with pytest.raises(ConfigError, match="no scheme 'plan'"):
        apply_overrides(cfg, ['model.plan.base="rule"'])
    with pytest.raises(ConfigError, match="scheme planner has no option 'bas'"):
        apply_overrides(cfg, ['model.planner.bas="rule"'])


def test_extends_merges_tables_and_the_file_wins(tmp_path):
    (tmp_path / "base.toml").write_text(
        "[train]\ngamma = 0.9\nupdates = 7\n[env]\nw_d = 0.5\nn_amrs = 4\n"
        "[model.proposed]\nbeta_actor = 2.0\nn_rotations = 30\n"
    )
    (tmp_path / "child.toml").write_text(
        'extends = "base.toml"\n[train]\nupdates = 9\n[env]\nn_amrs = 3\n'
        "[model.proposed]\nbeta_actor = 4.0\n"
    )
    cfg = load_config(tmp_path / "child.toml")
    assert (cfg.gamma, cfg.updates) == (0.9, 9)
    assert cfg.env == {"w_d": 0.5, "n_amrs": 3}
    assert cfg.model["proposed"] == {"beta_actor": 4.0, "n_rotations": 30}


@pytest.mark.parametrize(
    "text,message",
    [
        ("[train]\nscenario = 'lcd_factory'\n", "key 'scenario' belongs in the [env] table"),
        ("[train]\nbeta_critic = 10.0\n", "key 'beta_critic' belongs in a [model.<scheme>]"),
        ("[model.comp3]\nbeta_actor = 3.0\n", "scheme comp3 has no option 'beta_actor'"),
        ("[model.proposed]\nreadout = 3\n", "model.proposed.readout': must be a str"),
        ("[model.comp9]\nx = 1\n", "key 'model.comp9': unknown scheme"),
        ("[trian]\nx = 1\n", "unknown table or key 'trian'"),
        ("[train]\ncredit = 'shares'\n", "credit = shares needs advantage = gae"),
        ("[train]\nreward_scale = 0.0\n", "key 'reward_scale': must be a finite number > 0"),
        ('extends = "nowhere.toml"\n', "config file not found (extended by"),
    ],
)
def test_bad_configs_name_the_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_scheme_without_options_refuses_any():
    with pytest.raises(ConfigError, match="it takes none"):
        get_scheme("comp4").resolve({"hidden": 3})
