"""Variant names, their beta3 and their report cells (:mod:`sb3_damsgrad.experiments.common.variants`),
and the presets' positional arguments."""

from __future__ import annotations

import pytest
import torch

from sb3_damsgrad import PRESETS, DAmsGrad
from sb3_damsgrad.experiments.common.variants import check_beta3, display_name, expand_variants, parse_variant, timescale

#: DAmsGrad's positional arguments after params, each with a value no default has
POSITIONAL = {"lr": 0.02, "betas": (0.8, 0.95), "beta3": 0.97, "eps": 1e-6, "weight_decay": 0.01, "k_dof": 3.0}


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_a_presets_positional_arguments_land_where_damsgrads_do(name: str) -> None:
    args = tuple(POSITIONAL.values())
    expected = DAmsGrad([torch.zeros(1)], *args).defaults
    defaults = PRESETS[name]([torch.zeros(1)], *args).defaults
    assert {key: defaults[key] for key in POSITIONAL} == {key: expected[key] for key in POSITIONAL} == POSITIONAL


def test_a_swept_beta3_is_named_by_its_exact_value() -> None:
    # 6 significant digits (:g) would name 0.9999995 beta3=1, which reads back as t-AmsGrad
    assert parse_variant("td-amsgrad(beta3=0.9999995)").name == "td-amsgrad(beta3=0.9999995)"
    (swept,) = expand_variants([], [0.9999995], bases=("d-amsgrad",))
    assert swept.name == "d-amsgrad(beta3=0.9999995)" and parse_variant(swept.name) == swept


def test_beta3_is_taken_on_the_closed_unit_interval() -> None:
    assert check_beta3(0.0) == 0.0 and check_beta3(1.0) == 1.0  # 1.0 is AMSGrad's
    assert parse_variant("d-amsgrad(beta3=1.0)").beta3 == 1.0
    for beta3 in (-0.1, 1.0000001):
        with pytest.raises(ValueError, match=rf"beta3={beta3!r} must be in \[0, 1\]"):
            check_beta3(beta3)


def test_each_extra_beta3_is_added_to_every_base_before_the_next_beta3() -> None:
    names = [v.name for v in expand_variants(["adam"], [0.9, 0.99], bases=("d-amsgrad", "td-amsgrad"))]
    assert names == [
        "adam",
        "d-amsgrad(beta3=0.9)",
        "td-amsgrad(beta3=0.9)",
        "d-amsgrad(beta3=0.99)",
        "td-amsgrad(beta3=0.99)",
    ]


def test_timescale_cells() -> None:
    assert timescale(parse_variant("d-amsgrad")) == {
        "variant": "d-AmsGrad",
        "beta3": "0.99999",
        "1/(1-beta3)": "100000",  # not 1e+05
        "k_dof": "inf",
    }
    assert timescale(parse_variant("td-amsgrad(beta3=0.9995)")) == {
        "variant": "td-AmsGrad(beta3=0.9995)",
        "beta3": "0.9995",
        "1/(1-beta3)": "2000",
        "k_dof": "1",
    }
    assert timescale(parse_variant("amsgrad"))["1/(1-beta3)"] == "inf"
    assert timescale(parse_variant("t-adam"), betas=(0.9, 0.99))["1/(1-beta3)"] == "100"
    with pytest.raises(ValueError, match="torch-adam is not a DAmsGrad variant"):
        timescale(parse_variant("torch-adam"))


@pytest.mark.parametrize(
    ("name", "shown"),
    [
        ("td-amsgrad", "td-AmsGrad"),
        ("t-adam", "t-Adam"),
        ("t-amsgrad(beta3=0.999)", "t-AmsGrad(beta3=0.999)"),
        ("d-amsgrad(beta3=0.9999)", "d-AmsGrad(beta3=0.9999)"),
        ("adam", "Adam"),
        ("amsgrad", "AMSGrad"),
        ("torch-adam", "torch-adam"),
    ],
)
def test_display_name_keeps_the_suffix(name: str, shown: str) -> None:
    assert display_name(name) == shown
