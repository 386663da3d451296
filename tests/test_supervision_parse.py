"""The rule-based instruction parser: every LIBERO task language, paraphrases, multi-target, pronouns."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from mindvla.supervision.parse import RuleParser, parse, parse_roles, parse_targets, singular, target_ids

LIBERO_EXPECTED = {
    'pick up the black bowl between the plate and the ramekin and place it on the plate': ['black bowl'],
    'pick up the black bowl next to the ramekin and place it on the plate': ['black bowl'],
    'pick up the black bowl from table center and place it on the plate': ['black bowl'],
    'pick up the black bowl on the cookie box and place it on the plate': ['black bowl'],
    'pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate': ['black bowl'],
    'pick up the black bowl on the ramekin and place it on the plate': ['black bowl'],
    'pick up the black bowl next to the cookie box and place it on the plate': ['black bowl'],
    'pick up the black bowl on the stove and place it on the plate': ['black bowl'],
    'pick up the black bowl next to the plate and place it on the plate': ['black bowl'],
    'pick up the black bowl on the wooden cabinet and place it on the plate': ['black bowl'],
    'pick up the alphabet soup and place it in the basket': ['alphabet soup'],
    'pick up the cream cheese and place it in the basket': ['cream cheese'],
    'pick up the salad dressing and place it in the basket': ['salad dressing'],
    'pick up the bbq sauce and place it in the basket': ['bbq sauce'],
    'pick up the ketchup and place it in the basket': ['ketchup'],
    'pick up the tomato sauce and place it in the basket': ['tomato sauce'],
    'pick up the butter and place it in the basket': ['butter'],
    'pick up the milk and place it in the basket': ['milk'],
    'pick up the chocolate pudding and place it in the basket': ['chocolate pudding'],
    'pick up the orange juice and place it in the basket': ['orange juice'],
    'open the middle drawer of the cabinet': ['middle drawer'],
    'put the bowl on the stove': ['bowl'],
    'put the wine bottle on top of the cabinet': ['wine bottle'],
    'open the top drawer and put the bowl inside': ['top drawer', 'bowl'],
    'put the bowl on top of the cabinet': ['bowl'],
    'push the plate to the front of the stove': ['plate'],
    'put the cream cheese in the bowl': ['cream cheese'],
    'turn on the stove': ['stove'],
    'put the bowl on the plate': ['bowl'],
    'put the wine bottle on the rack': ['wine bottle'],
    'put both the alphabet soup and the tomato sauce in the basket': ['alphabet soup', 'tomato sauce'],
    'put both the cream cheese box and the butter in the basket': ['cream cheese box', 'butter'],
    'turn on the stove and put the moka pot on it': ['stove', 'moka pot'],
    'put the black bowl in the bottom drawer of the cabinet and close it': ['black bowl', 'bottom drawer'],
    'put the white mug on the left plate and put the yellow and white mug on the right plate': ['white mug', 'yellow and white mug'],  # noqa: E501
    'pick up the book and place it in the back compartment of the caddy': ['book'],
    'put the white mug on the plate and put the chocolate pudding to the right of the plate': ['white mug', 'chocolate pudding'],  # noqa: E501
    'put both the alphabet soup and the cream cheese box in the basket': ['alphabet soup', 'cream cheese box'],
    'put both moka pots on the stove': ['moka pot', 'moka pot'],
    'put the yellow and white mug in the microwave and close it': ['yellow and white mug', 'microwave'],
    'close the top drawer of the cabinet': ['top drawer'],
    'close the top drawer of the cabinet and put the black bowl on top of it': ['top drawer', 'black bowl'],
    'put the black bowl in the top drawer of the cabinet': ['black bowl'],
    'put the butter at the back in the top drawer of the cabinet and close it': ['butter', 'top drawer'],
    'put the butter at the front in the top drawer of the cabinet and close it': ['butter', 'top drawer'],
    'put the chocolate pudding in the top drawer of the cabinet and close it': ['chocolate pudding', 'top drawer'],
    'open the bottom drawer of the cabinet': ['bottom drawer'],
    'open the top drawer of the cabinet': ['top drawer'],
    'open the top drawer of the cabinet and put the bowl in it': ['top drawer', 'bowl'],
    'put the black bowl on the plate': ['black bowl'],
    'put the black bowl on top of the cabinet': ['black bowl'],
    'put the black bowl at the back on the plate': ['black bowl'],
    'put the black bowl at the front on the plate': ['black bowl'],
    'put the middle black bowl on the plate': ['middle black bowl'],
    'put the middle black bowl on top of the cabinet': ['middle black bowl'],
    'stack the black bowl at the front on the black bowl in the middle': ['black bowl'],
    'stack the middle black bowl on the back black bowl': ['middle black bowl'],
    'put the frying pan on the stove': ['frying pan'],
    'put the moka pot on the stove': ['moka pot'],
    'turn on the stove and put the frying pan on it': ['stove', 'frying pan'],
    'close the bottom drawer of the cabinet': ['bottom drawer'],
    'close the bottom drawer of the cabinet and open the top drawer': ['bottom drawer', 'top drawer'],
    'put the black bowl in the bottom drawer of the cabinet': ['black bowl'],
    'put the wine bottle in the bottom drawer of the cabinet': ['wine bottle'],
    'put the wine bottle on the wine rack': ['wine bottle'],
    'put the ketchup in the top drawer of the cabinet': ['ketchup'],
    'close the microwave': ['microwave'],
    'put the yellow and white mug to the front of the white mug': ['yellow and white mug'],
    'open the microwave': ['microwave'],
    'put the white bowl on the plate': ['white bowl'],
    'put the white bowl to the right of the plate': ['white bowl'],
    'put the right moka pot on the stove': ['right moka pot'],
    'turn off the stove': ['stove'],
    'put the frying pan on the cabinet shelf': ['frying pan'],
    'put the frying pan on top of the cabinet': ['frying pan'],
    'put the frying pan under the cabinet shelf': ['frying pan'],
    'put the white bowl on top of the cabinet': ['white bowl'],
    'pick up the alphabet soup and put it in the basket': ['alphabet soup'],
    'pick up the cream cheese box and put it in the basket': ['cream cheese box'],
    'pick up the ketchup and put it in the basket': ['ketchup'],
    'pick up the tomato sauce and put it in the basket': ['tomato sauce'],
    'pick up the butter and put it in the basket': ['butter'],
    'pick up the milk and put it in the basket': ['milk'],
    'pick up the orange juice and put it in the basket': ['orange juice'],
    'pick up the alphabet soup and put it in the tray': ['alphabet soup'],
    'pick up the butter and put it in the tray': ['butter'],
    'pick up the cream cheese and put it in the tray': ['cream cheese'],
    'pick up the ketchup and put it in the tray': ['ketchup'],
    'pick up the tomato sauce and put it in the tray': ['tomato sauce'],
    'pick up the black bowl on the left and put it in the tray': ['black bowl'],
    'pick up the chocolate pudding and put it in the tray': ['chocolate pudding'],
    'pick up the salad dressing and put it in the tray': ['salad dressing'],
    'stack the left bowl on the right bowl and place them in the tray': ['left bowl', 'right bowl'],
    'stack the right bowl on the left bowl and place them in the tray': ['right bowl', 'left bowl'],
    'put the red mug on the left plate': ['red mug'],
    'put the red mug on the right plate': ['red mug'],
    'put the white mug on the left plate': ['white mug'],  # noqa: E501
    'put the yellow and white mug on the right plate': ['yellow and white mug'],
    'put the chocolate pudding to the left of the plate': ['chocolate pudding'],
    'put the chocolate pudding to the right of the plate': ['chocolate pudding'],
    'put the red mug on the plate': ['red mug'],
    'put the white mug on the plate': ['white mug'],  # noqa: E501
    'pick up the book and place it in the front compartment of the caddy': ['book'],
    'pick up the book and place it in the left compartment of the caddy': ['book'],
    'pick up the book and place it in the right compartment of the caddy': ['book'],
    'pick up the yellow and white mug and place it to the right of the caddy': ['yellow and white mug'],
    'pick up the red mug and place it to the right of the caddy': ['red mug'],
    'pick up the white mug and place it to the right of the caddy': ['white mug'],
    'pick up the book in the middle and place it on the cabinet shelf': ['book'],
    'pick up the book on the left and place it on top of the shelf': ['book'],
    'pick up the book on the right and place it on the cabinet shelf': ['book'],
    'pick up the book on the right and place it under the cabinet shelf': ['book'],
}

HAND_WRITTEN = [
    # the examples
    ("put the potato and then the banana into the basket", ["potato", "banana"]),
    ("put the bowl in the drawer and close it", ["bowl", "drawer"]),
    ("put both moka pots on the stove", ["moka pot", "moka pot"]),
    # paraphrased verbs
    ("lift the red cup and set it down on the saucer", ["red cup"]),
    ("grab the ketchup and drop it in the bin", ["ketchup"]),
    ("take the mug out of the microwave and shut it", ["mug", "microwave"]),
    ("slide open the drawer and put the spoon inside", ["drawer", "spoon"]),
    ("slide the drawer open, then put the fork in it", ["drawer", "fork"]),
    ("switch on the lamp", ["lamp"]),
    ("switch off the lamp", ["lamp"]),
    ("turn the stove off", ["stove"]),
    ("Turn the stove on, then put the pot on it.", ["stove", "pot"]),
    ("shut the microwave door", ["microwave door"]),
    ("Please pick the sponge up and put it next to the sink.", ["sponge"]),
    ("can you put the green block on top of the blue block", ["green block"]),
    ("set the black bowl on the plate", ["black bowl"]),
    ("move the ketchup next to the plate", ["ketchup"]),
    ("push the mug under the coffee machine", ["mug"]),
    ("take the can out and put it on the table", ["can"]),
    ("first open the cabinet door, then take out the can", ["cabinet door", "can"]),
    # metaworld-style
    ("press the button", ["button"]),
    ("close the drawer", ["drawer"]),
    ("push the block to the goal", ["block"]),
    ("pick up the puck and place it at the goal", ["puck"]),
    ("reach the goal position", []),
    ("lock the door by turning the lock", ["lock"]),
    ("use the stick to push the bottle", ["stick"]),
    ("use the stick to push the bottle and then pick up the cup", ["stick", "cup"]),
    ("put the hand into the hole", []),
    ("hammer the nail into the wall", ["nail"]),
    ("kick the ball into the goal", ["ball"]),
    ("slide the plate back sideways out of the goal", ["plate"]),
    ("take the round nut off the peg", ["round nut"]),
    ("turn the faucet off", ["faucet"]),
    ("pull the handle up from the side", ["handle"]),
    # multi-target, conjunctions, commas, gapping
    ("put the ketchup and the mustard in the basket", ["ketchup", "mustard"]),
    ("grab the ketchup, and then the mustard, and drop them in the bin", ["ketchup", "mustard"]),
    ("put the bowl on the plate and the cup in the sink", ["bowl", "cup"]),
    ("pick up the cup, put it in the sink, then pick up the plate and put it on the rack", ["cup", "plate"]),
    ("put the bowl on the stove. then turn on the stove", ["bowl", "stove"]),
    ("place two apples in the bowl", ["apple", "apple"]),
    ("put both of the bowls in the sink", ["bowl", "bowl"]),
    # pronouns: articulation verbs take the latest argument, transport verbs the latest moved object
    ("open the drawer, put the bowl in it and close it", ["drawer", "bowl", "drawer"]),
    ("put the bowl inside the drawer then shut it", ["bowl", "drawer"]),
    ("put the mug in the microwave, close it, and turn it on", ["mug", "microwave", "microwave"]),
    ("put the bowl on the plate and then move it to the stove", ["bowl", "bowl"]),
    ("stack the left bowl on the right bowl and place them in the tray", ["left bowl", "right bowl"]),
]


def test_all_libero_languages_expected() -> None:
    for text, want in LIBERO_EXPECTED.items():
        assert parse_targets(text) == want, text


@pytest.mark.parametrize("text,want", HAND_WRITTEN)
def test_hand_written(text: str, want: list[str]) -> None:
    assert parse_targets(text) == want


def test_libero_benchmark_languages(tmp_path) -> None:
    """All 130 task languages of the installed LIBERO benchmark parse to in-text, non-empty targets."""
    os.environ.setdefault("LIBERO_CONFIG_PATH", str(tmp_path))
    benchmark = pytest.importorskip("libero.libero.benchmark")
    d = benchmark.get_benchmark_dict()
    n = 0
    for suite in ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90"):
        b = d[suite]()
        for i in range(b.n_tasks):
            lang = b.get_task(i).language
            got = parse_targets(lang)
            assert got, lang
            for p in got:
                assert singular(p.split()[-1]) in lang or p.split()[-1] in lang, (p, lang)
            if lang in LIBERO_EXPECTED:
                assert got == LIBERO_EXPECTED[lang]
            n += 1
    assert n == 130


def test_entities_and_ids() -> None:
    ts = parse("put both moka pots on the stove")
    assert [t.entity for t in ts] == [0, 1]
    assert target_ids([t.phrase for t in ts], [t.entity for t in ts]) == ["moka_pot", "moka_pot#2"]
    ts = parse("put the bowl on the plate and then move it to the stove")
    assert ts[0].entity == ts[1].entity
    assert target_ids([t.phrase for t in ts], [t.entity for t in ts]) == ["bowl", "bowl"]
    t = parse("open the top drawer of the cabinet")[0]
    assert (t.phrase, t.verb, t.modifier) == ("top drawer", "open", "of the cabinet")
    assert parse("pick up the alphabet soup and place it in the basket")[0].verb == "place"


def test_cli_parse_prints_one_array_per_line() -> None:
    out = subprocess.run([sys.executable, "-m", "mindvla_cli", "supervise", "parse",
                          "put both moka pots on the stove", "turn on the stove"],
                         capture_output=True, text=True, check=True).stdout.splitlines()
    assert [json.loads(x) for x in out] == [["moka pot", "moka pot"], ["stove"]]
    roles = subprocess.run([sys.executable, "-m", "mindvla_cli", "supervise", "parse", "--roles",
                            "put both moka pots on the stove"], capture_output=True, text=True, check=True).stdout
    assert json.loads(roles) == {"targets": ["moka pot", "moka pot"], "destinations": ["stove"]}


@pytest.mark.parametrize("text,targets,destinations", [
    ("put the potato and then the banana into the basket", ["potato", "banana"], ["basket"]),
    ("put the bowl in the drawer and close it", ["bowl", "drawer"], ["drawer"]),
    ("pick up the black bowl between the plate and the ramekin and place it on the plate", ["black bowl"], ["plate"]),
    ("turn on the stove", ["stove"], []),
    ("put the white mug on the left plate and put the yellow and white mug on the right plate",
     ["white mug", "yellow and white mug"], ["left plate", "right plate"]),
])
def test_roles_keep_destinations_apart_from_the_manipulated_targets(text, targets, destinations) -> None:
    roles = parse_roles(text)
    assert roles.targets == targets == parse_targets(text)
    assert roles.destinations == destinations
    assert RuleParser().roles(text) == roles and RuleParser().parse(text) == targets
