import pytest

from ninjadesc.config import PRESETS, Config, get_preset, load_config


def test_presets_resolve_and_differ():
    cfgs = {p: get_preset(p) for p in PRESETS}
    assert {"tiny", "cpu", "paper"} <= set(cfgs)
    assert cfgs["paper"].images.size == 256 and cfgs["paper"].keypoints.max_keypoints == 1000
    assert cfgs["paper"].inversion.widths == [64, 128, 256, 512, 1024]
    assert cfgs["cpu"].images.size == 128 and cfgs["cpu"].images.detect_size == 256
    assert cfgs["cpu"].keypoints.max_keypoints == 250
    assert cfgs["tiny"].images.size == 64
    for name, c in cfgs.items():
        assert c.preset == name


def test_yaml_round_trip(tmp_path):
    cfg = get_preset("cpu").with_overrides(["attack.steps=123", "joint_stage.lam=2.5"])
    cfg.save(tmp_path / "config.yaml")
    back = Config.load(tmp_path / "config.yaml")
    assert back == cfg
    assert back.attack.steps == 123 and back.joint_stage.lam == 2.5


def test_overrides_parse_yaml_scalars_and_types():
    cfg = get_preset("tiny").with_overrides(["utility_stage.lr=1e-3", "inversion.widths=[4, 8]",
                                             "recon.weights=null", "images.flip=false"])
    assert cfg.utility_stage.lr == pytest.approx(1e-3) and isinstance(cfg.utility_stage.lr, float)
    assert cfg.inversion.widths == [4, 8]
    assert cfg.recon.weights is None and cfg.images.flip is False
    # on the command line off / no are strings (YAML 1.1 would read booleans); true / false stay booleans
    assert get_preset("tiny").with_overrides(["runtime.amp=off"]).runtime.amp == "off"
    assert get_preset("tiny").with_overrides(["images.flip=False"]).images.flip is False
    with pytest.raises(ValueError, match="must be of type bool"):
        get_preset("tiny").with_overrides(["images.flip=no"])


@pytest.mark.parametrize("bad, msg", [
    (["attack.stepz=3"], "unknown config key"),
    (["nosection.x=1"], "unknown config key"),
    (["attack.steps=abc"], "must be of type int"),
    (["attack.steps"], "must look like"),
])
def test_bad_overrides_are_clear(bad, msg):
    with pytest.raises(ValueError, match=msg):
        get_preset("tiny").with_overrides(bad)


def test_unknown_preset():
    with pytest.raises(ValueError, match="unknown preset"):
        get_preset("huge")


def test_an_unquoted_off_in_a_config_file_says_to_quote_it(tmp_path):
    (tmp_path / "c.yaml").write_text("runtime:\n  amp: off\n")
    with pytest.raises(ValueError, match="quote the value"):
        load_config(config_file=tmp_path / "c.yaml")
    (tmp_path / "c.yaml").write_text("runtime:\n  amp: 'off'\n")
    assert load_config(config_file=tmp_path / "c.yaml").runtime.amp == "off"


def test_load_config_from_file_with_overrides(tmp_path):
    get_preset("tiny").save(tmp_path / "c.yaml")
    cfg = load_config(config_file=tmp_path / "c.yaml", overrides=["runtime.seed=7"])
    assert cfg.preset == "tiny" and cfg.runtime.seed == 7
    (tmp_path / "bad.yaml").write_text("images: {sizee: 3}\n")
    with pytest.raises(ValueError, match="unknown config key"):
        load_config(config_file=tmp_path / "bad.yaml")


def test_config_with_the_old_absolute_inverse_weight_loads_as_a_ratio(tmp_path):
    """A run folder written when Ψ's weight was absolute (``joint_stage.inverse_weight``, Θ:
    L_util − λ·L_recon − w·L_inv) loads with the same objective, ``inverse_ratio`` = w / λ."""
    import yaml

    d = get_preset("cpu").to_dict()
    js = d["joint_stage"]
    del js["inverse_ratio"]
    js.update(lam=10.0, inverse_weight=3.0)
    (tmp_path / "old.yaml").write_text(yaml.safe_dump(d))
    cfg = Config.load(tmp_path / "old.yaml")
    assert cfg.joint_stage.inverse_ratio == pytest.approx(0.3)
    assert cfg.joint_stage.lam * cfg.joint_stage.inverse_ratio == pytest.approx(3.0)
    js.update(lam=0.0, inverse_weight=0.0)
    (tmp_path / "off.yaml").write_text(yaml.safe_dump(d))
    assert Config.load(tmp_path / "off.yaml").joint_stage.inverse_ratio == 0.0
    js.update(inverse_weight=3.0)
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(d))
    with pytest.raises(ValueError, match="inverse_ratio"):
        Config.load(tmp_path / "bad.yaml")
    with pytest.raises(ValueError, match="unknown config key"):  # the old name is not a settable key
        get_preset("cpu").with_overrides(["joint_stage.inverse_weight=3"])


def test_a_config_from_before_the_inverse_attack_converged_keeps_its_fixed_budget(tmp_path):
    """A config written when the learned inverse trained a fixed ``attack.inverse_mlp_steps`` loads
    with ``inverse_mlp_max_steps = 0`` (one round: what it ran), so that a cell it describes is stale
    against today's presets; ``config_difference`` can leave such a setting out."""
    import yaml

    from ninjadesc.config import config_difference

    d = get_preset("cpu").to_dict()
    del d["attack"]["inverse_mlp_max_steps"]
    (tmp_path / "old.yaml").write_text(yaml.safe_dump(d))
    old = Config.load(tmp_path / "old.yaml")
    assert old.attack.inverse_mlp_max_steps == 0 and old.attack.inverse_mlp_steps == 2000
    now = get_preset("cpu")
    assert now.attack.inverse_mlp_max_steps > now.attack.inverse_mlp_steps
    assert config_difference(old, now, ("attack",)) == (
        f"attack.inverse_mlp_max_steps is 0 there, {now.attack.inverse_mlp_max_steps} here")
    assert config_difference(old, now, ("attack",), ignore=("attack.inverse_mlp_max_steps",)) is None
    assert config_difference(old, now, ("images", "attack.inverse_mlp_steps")) is None
    # given to a new command (--config), it gets its preset's cap: today's attack, not the old one
    from ninjadesc.config import load_config

    again = load_config(config_file=tmp_path / "old.yaml")
    assert again.attack.inverse_mlp_max_steps == now.attack.inverse_mlp_max_steps
    assert load_config(config_file=tmp_path / "old.yaml", overrides=["attack.inverse_mlp_max_steps=0"]
                       ).attack.inverse_mlp_max_steps == 0


def test_the_inverses_round_is_a_setting_of_the_lambda_cells_and_of_no_other_attack():
    """Ψ starts from one round of the attack's regressor, so a λ cell is stale when
    ``attack.inverse_mlp_steps`` changes; a direct attack cell ignores it and the cap."""
    from ninjadesc.bench.cells import LAM_SECTIONS, attack_ignores
    from ninjadesc.config import config_difference

    now = get_preset("cpu")
    longer = now.with_overrides(["attack.inverse_mlp_steps=3000", "attack.inverse_mlp_max_steps=9000"])
    assert config_difference(longer, now, LAM_SECTIONS) == "attack.inverse_mlp_steps is 3000 there, 2000 here"
    assert config_difference(longer, now, ("attack",), ignore=attack_ignores("direct")) is None
    assert config_difference(longer, now, ("attack",), ignore=attack_ignores("inverse-mlp")) is not None
