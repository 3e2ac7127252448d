"""Inference profiles: each resolves to the documented settings on CPUs with and without bf16,
explicit settings override, bad values name what is accepted, and the realtime scale is measured."""
from __future__ import annotations

import pytest

from cot_stereo_ros.config import config_path
from cot_stereo_ros.profiles import (BALANCED_FUSION, PROFILES, REALTIME_FUSION, ProfileError, cpu_has_bf16,
                                     fastest_precision,
                                     pick_realtime_scale, pick_realtime_setting, resolve_profile)

RT_FUSION = str(config_path(REALTIME_FUSION))
BAL_FUSION = str(config_path(BALANCED_FUSION))

DOC = {  # the table of cot_stereo_ros/profiles.py and the README
    ("accurate", False): {"scale": 1.0, "precision": "auto", "fill_inconsistent": True, "occlusion": "range",
                          "fuse_sgbm": True, "fuse_bm": False, "fuse_sgbm_config": None},
    ("accurate", True): {"scale": 1.0, "precision": "auto", "fill_inconsistent": True, "occlusion": "range",
                         "fuse_sgbm": True, "fuse_bm": False, "fuse_sgbm_config": None},
    ("balanced", False): {"scale": 0.8, "precision": "fp32", "fill_inconsistent": True, "occlusion": "range",
                          "fuse_sgbm": True, "fuse_bm": False, "fuse_sgbm_config": BAL_FUSION},
    ("balanced", True): {"scale": 0.8, "precision": "bf16", "fill_inconsistent": True, "occlusion": "range",
                         "fuse_sgbm": True, "fuse_bm": False, "fuse_sgbm_config": BAL_FUSION},
    ("realtime", False): {"scale": "auto", "precision": "fp32", "fill_inconsistent": False, "occlusion": "none",
                          "fuse_sgbm": True, "fuse_bm": False, "fuse_sgbm_config": RT_FUSION},
    ("realtime", True): {"scale": "auto", "precision": "bf16", "fill_inconsistent": False, "occlusion": "none",
                         "fuse_sgbm": True, "fuse_bm": False, "fuse_sgbm_config": RT_FUSION},
}


@pytest.mark.parametrize("profile,bf16", sorted(DOC))
def test_each_profile_gives_the_documented_settings(profile, bf16):
    assert resolve_profile(profile, bf16=bf16).settings == DOC[(profile, bf16)]


def test_explicit_settings_override_the_profile():
    r = resolve_profile("realtime", {"scale": 0.6, "fill_inconsistent": True, "precision": None, "fuse_sgbm": False},
                        bf16=True)
    assert r.settings == {"scale": 0.6, "precision": "bf16", "fill_inconsistent": True, "occlusion": "none",
                          "fuse_sgbm": False, "fuse_bm": False, "fuse_sgbm_config": RT_FUSION}
    assert any("scale 0.6 given explicitly" in x for x in r.reasons)
    assert resolve_profile("balanced", {"precision": "fp32"}, bf16=True).settings["precision"] == "fp32"
    assert resolve_profile("realtime", device="cuda:0").settings["precision"] == "fp16"
    # the user's fusion file replaces the realtime profile's; an empty one (the node's default) does not
    assert resolve_profile("realtime", {"fuse_sgbm_config": "/my/fusion.yaml"}).settings["fuse_sgbm_config"] == \
        "/my/fusion.yaml"
    assert resolve_profile("realtime", {"fuse_sgbm_config": ""}).settings["fuse_sgbm_config"] == RT_FUSION
    assert "fuse_sgbm_config" in resolve_profile("realtime").summary()


def test_an_explicit_matcher_replaces_the_profiles():
    r = resolve_profile("balanced", {"fuse_bm": True})  # StereoBM asked for: the profile's SGBM gives way
    assert r.settings["fuse_bm"] and not r.settings["fuse_sgbm"] and any("fuse_sgbm false" in x for x in r.reasons)
    r = resolve_profile("accurate", {"fuse_bm": True})
    assert r.settings["fuse_bm"] and not r.settings["fuse_sgbm"]
    r = resolve_profile("accurate", {"fuse_bm": True, "fuse_sgbm": True})  # both given: both (SGBM first)
    assert r.settings["fuse_bm"] and r.settings["fuse_sgbm"]
    r = resolve_profile("realtime", {"fuse_bm": True})  # realtime's half-resolution SGBM gives way too
    assert r.settings["fuse_bm"] and not r.settings["fuse_sgbm"]


def test_bad_profile_lists_what_is_accepted():
    with pytest.raises(ProfileError, match="accurate, balanced, realtime"):
        resolve_profile("fastest")
    assert PROFILES == ("accurate", "balanced", "realtime")


def test_cpu_capability_is_read_from_the_flags(tmp_path):
    assert cpu_has_bf16({"avx2", "amx_bf16"}) and cpu_has_bf16({"avx512_bf16"}) and not cpu_has_bf16({"avx2", "fma"})
    assert fastest_precision("cpu", bf16=False)[0] == "fp32" and fastest_precision("cpu", bf16=True)[0] == "bf16"


def test_realtime_scale_is_the_largest_that_meets_sgbm():
    """With a virtual clock: each call advances it by that call's cost (no real timing in tests)."""
    clock = [0.0]
    cost = {1.0: 0.012, 0.9: 0.010, 0.8: 0.007, 0.75: 0.006}
    calls = []

    def network(s):
        calls.append(s)
        clock[0] += cost.get(s, 0.001)

    def sgbm():
        clock[0] += 0.008

    scale, timing = pick_realtime_scale(network, sgbm, runs=2, timer=lambda: clock[0])
    assert scale == 0.8 and set(timing["network_s"]) == {1.0, 0.9, 0.8} and 0.75 not in calls
    assert timing["sgbm_s"] == pytest.approx(0.008) and timing["network_s"][0.8] == pytest.approx(0.007)
    assert pick_realtime_scale(network, sgbm, runs=2, timer=lambda: clock[0], budget=0.85)[0] == 0.75  # 0.875 > 0.85

    def slow(s):
        clock[0] += 0.004

    assert pick_realtime_scale(slow, lambda: None, runs=1, timer=lambda: clock[0])[0] == 0.5  # none meets SGBM


def test_realtime_keeps_its_fusion_at_the_smallest_scale_unless_slower_than_sgbm():
    """Virtual clock: the fusion costs a fixed amount on top of the network's scale-dependent cost."""
    clock = [0.0]
    cost = {1.0: 0.012, 0.9: 0.010, 0.8: 0.008, 0.75: 0.007, 0.7: 0.006, 0.6: 0.005, 0.5: 0.004}

    def sgbm():
        clock[0] += 0.010

    def run_with(fusion_cost):
        def run(s, fused):
            clock[0] += cost[s] + (fusion_cost if fused else 0.0)
        return run

    scale, fused, timing = pick_realtime_setting(run_with(0.0035), sgbm, True, runs=1, rounds=1, timer=lambda: clock[0])
    assert (scale, fused) == (0.6, True) and timing["ratio"][0.6] == pytest.approx(0.85)
    scale, fused, timing = pick_realtime_setting(run_with(0.0055), sgbm, True, runs=1, rounds=1, timer=lambda: clock[0])
    assert (scale, fused) == (0.5, True) and timing["ratio"][0.5] == pytest.approx(0.95)  # over the budget, under SGBM
    scale, fused, timing = pick_realtime_setting(run_with(0.0065), sgbm, True, runs=1, rounds=1, timer=lambda: clock[0])
    assert (scale, fused) == (0.8, False) and timing["fused"]["ratio"][0.5] == pytest.approx(1.05)  # slower: dropped
    assert pick_realtime_setting(run_with(0.5), sgbm, False, runs=1, rounds=1, timer=lambda: clock[0])[:2] == (0.8, False)


def test_realtime_scale_is_not_fooled_by_one_fast_moment_of_sgbm():
    """The host is twice as fast for SGBM's first block only: the median over rounds of the blocks'
    ratios still accepts the scale that meets SGBM's usual time (one SGBM figure would not)."""
    clock = [0.0]
    sgbm_blocks = [0]

    def network(s):
        clock[0] += {1.0: 0.012, 0.9: 0.010}.get(s, 0.007)

    def sgbm():
        clock[0] += 0.004 if sgbm_blocks[0] < 3 else 0.008  # the warm-up and the first block of 2 runs are fast
        sgbm_blocks[0] += 1

    scale, timing = pick_realtime_scale(network, sgbm, runs=2, rounds=3, timer=lambda: clock[0])
    assert scale == 0.8 and timing["ratio"][0.8] == pytest.approx(0.875)
    assert timing["ratio"][1.0] > 1.0 and timing["network_s"][0.9] == pytest.approx(0.010)
    with pytest.raises(ValueError, match="at least one scale"):
        pick_realtime_scale(network, sgbm, scales=())


def test_node_profile_parameter_resolves_with_explicit_overrides(ros_context):
    pytest.importorskip("rclpy")
    from rclpy.parameter import Parameter

    from cot_stereo_ros.ros.node import DisparityNode, NodeConfigError

    class Engine:
        model_name, max_disp, scale = "fake", 48, 1.0

        def infer(self, left, right):
            raise AssertionError("not called")

    node = DisparityNode(engine=Engine(), context=ros_context, parameter_overrides=[
        Parameter("profile", value="realtime"), Parameter("scale", value=0.7)])
    try:
        assert node._profile.settings["scale"] == 0.7 and node._profile.settings["occlusion"] == "none"
        assert node._profile.settings["fill_inconsistent"] is False and "profile realtime" in node.summary()
        assert "occlusion" not in node._settings.outputs
    finally:
        node.destroy_node()
    with pytest.raises(NodeConfigError, match="accurate, balanced, realtime"):
        DisparityNode(engine=Engine(), context=ros_context, parameter_overrides=[Parameter("profile", value="fast")])


def test_node_fuse_sgbm_config_reaches_the_engine_and_bad_keys_are_named(ros_context, tmp_path):
    pytest.importorskip("rclpy")
    from rclpy.parameter import Parameter

    from cot_stereo_ros.ros.node import DisparityNode, NodeConfigError

    good = tmp_path / "one_run.yaml"
    good.write_text("lr_tolerance: 0.0\nuniqueness: 20\nsgbm_select: {ratio: 0.5}\n")
    node = DisparityNode(context=ros_context, parameter_overrides=[Parameter("fuse_sgbm_config", value=str(good))])
    try:
        assert node.engine.fuse_sgbm and node.engine.fusion.lr_tolerance == 0.0 and node.engine.fusion.uniqueness == 20
        assert node.engine.selection.enabled and node.engine.selection.ratio == 0.5
    finally:
        node.destroy_node()
    for text, error in (("sgbm_select: {enabled: false}\n", None), ("sgbm_select: {ration: 0.5}\n", "unknown sgbm_select key"),
                        ("sgbm_select: off\n", "sgbm_select settings must be a mapping")):
        (tmp_path / "select.yaml").write_text(text)
        override = [Parameter("fuse_sgbm_config", value=str(tmp_path / "select.yaml"))]
        if error:
            with pytest.raises(NodeConfigError, match=f"fuse_sgbm_config .*select.yaml.*{error}"):
                DisparityNode(context=ros_context, parameter_overrides=override)
            continue
        node = DisparityNode(context=ros_context, parameter_overrides=override)
        try:
            assert node.engine.fuse_sgbm and not node.engine.selection.enabled
        finally:
            node.destroy_node()
    bad = tmp_path / "typo.yaml"
    bad.write_text("lr_tolerence: 0.0\n")
    with pytest.raises(NodeConfigError, match="fuse_sgbm_config .*typo.yaml.*unknown proxy key"):
        DisparityNode(context=ros_context, parameter_overrides=[Parameter("fuse_sgbm_config", value=str(bad))])
    with pytest.raises(NodeConfigError, match="fuse_sgbm_config"):
        DisparityNode(context=ros_context, parameter_overrides=[Parameter("fuse_sgbm_config",
                                                                          value=str(tmp_path / "none.yaml"))])


def test_node_realtime_profile_fuses_sgbm_at_half_resolution_without_the_slow_steps(ros_context, tmp_path):
    pytest.importorskip("rclpy")
    from rclpy.parameter import Parameter

    from cot_stereo_ros.ros.node import DisparityNode

    node = DisparityNode(context=ros_context, parameter_overrides=[Parameter("profile", value="realtime"),
                                                                   Parameter("scale", value=0.6)])
    try:
        e = node.engine
        assert e.fuse_sgbm and e.fusion.resolution == 0.5 and e.fusion.lr_tolerance == 0.0
        assert not e.selection.enabled and not e.plane_completion and not e.fill_inconsistent
        assert "at 0.5 resolution" in node.summary()
    finally:
        node.destroy_node()
    own = tmp_path / "mine.yaml"
    own.write_text("uniqueness: 20\n")  # the user's file replaces the profile's: full resolution, its own tests
    node = DisparityNode(context=ros_context, parameter_overrides=[Parameter("profile", value="realtime"),
                                                                   Parameter("scale", value=0.6),
                                                                   Parameter("fuse_sgbm_config", value=str(own))])
    try:
        assert node.engine.fusion.resolution == 1.0 and node.engine.fusion.uniqueness == 20
    finally:
        node.destroy_node()


def test_node_balanced_profile_fuses_half_size_sgbm_and_an_explicit_matcher_replaces_it(ros_context):
    pytest.importorskip("rclpy")
    from rclpy.parameter import Parameter

    from cot_stereo_ros.ros.node import DisparityNode

    node = DisparityNode(context=ros_context, parameter_overrides=[Parameter("profile", value="balanced")])
    try:
        e = node.engine
        assert e.fuse_sgbm and not e.fuse_bm and e.fusion.resolution == 0.5 and e.fusion.lr_tolerance == 1.0
        assert not e.selection.enabled and not e.plane_completion and e.fill_inconsistent
        assert "fuse_sgbm true" in node.summary() and "at 0.5 resolution" in node.summary()
    finally:
        node.destroy_node()
    node = DisparityNode(context=ros_context, parameter_overrides=[Parameter("profile", value="balanced"),
                                                                   Parameter("fuse_bm", value=True)])
    try:
        assert node.engine.fuse_bm and not node.engine.fuse_sgbm and "StereoBM matches fused" in node.summary()
    finally:
        node.destroy_node()
    node = DisparityNode(context=ros_context, parameter_overrides=[Parameter("fuse_sgbm", value=True),
                                                                   Parameter("fuse_bm", value=True)])
    try:  # both given: SGBM's matches, and StereoBM's where SGBM is not confident
        assert node.engine.fuse_sgbm and node.engine.fuse_bm
        assert "SGBM and StereoBM matches fused" in node.summary()
    finally:
        node.destroy_node()
