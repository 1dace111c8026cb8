"""Seeded SimLingo-style driving commentary and VQA answers, for building and judging vocabularies.

SimLingo's language labels are template-based (its dataset_generation/language_labels): a
commentary is "<route action>. <speed action><reason>.[ <attention note>.]" with slots for the
cause object ("<colour> <vehicle type> that is to the front left"), its distance ("in 12.5
meters"), and each action replaced by one of ~20 paraphrases; the VQA answers (DriveLM-style)
state lights, lanes, objects and their motion. This module writes its own phrase lists in that
structure (our wording, not SimLingo's files) and draws utterances from them, seeded.

Two held-out splits:
- by scene (`split="all"`, another seed): the same phrase inventory, new draws of every slot and
  number. SimLingo's labels come from a closed set of templates and paraphrases that its
  training data covers, so this is what a deployed student says on new scenes.
- by phrase (`split="train"` vs `"held-out"`): `PhraseSplit(seed)` moves a quarter of every phrase
  list (paraphrases, colours, vehicle types, reasons, answers) into a held-out part, so held-out
  text uses words the training text never saw: the stress case of wording the data lacks.

    python benchmarks/commentary_text.py --split all --count 20000 --seed 0 > train.txt
"""

from __future__ import annotations

import argparse
import random

ROUTE = ["Follow the route", "Turn left", "Turn right", "Go straight at the junction", "Prepare to do a lane change",
         "Change to the left lane", "Change to the right lane", "Go around the {obstacle}",
         "Prepare to go around the {obstacle}", "Stay on your current lane to go around the {obstacle}",
         "Return to your original route after avoiding the obstacle", "Give way to the emergency vehicle",
         "Stay on your current lane to give way to the emergency vehicle", "Exit the parking space",
         "Merge into the traffic on the highway", "Take the next exit", "Keep to the right side of the lane"]
OBSTACLES = ["construction site", "parked vehicle", "accident", "open car door", "broken down truck",
             "traffic cones", "vehicle on the side lane"]
SPEED = {
    "decelerate": ["Decelerate", "Slow down", "Reduce your speed", "Brake gently", "Lower your speed",
                   "Ease off the throttle", "Decrease the speed", "Slow the car", "Drop your speed", "Apply the brakes"],
    "accelerate": ["Accelerate", "Speed up", "Increase your speed", "Pick up speed", "Go faster",
                   "Press the throttle", "Gain speed", "Raise your speed"],
    "keep": ["Maintain your current speed", "Keep your speed steady", "Hold your current speed",
             "Continue at the same speed", "Stay at this speed", "Keep the pace", "Do not change your speed",
             "Drive on at this speed"],
    "keep_low": ["Maintain the reduced speed", "Keep driving slowly", "Stay at the lower speed",
                 "Hold the reduced pace", "Continue at the slower speed", "Keep the speed low"],
    "stopped": ["Remain stopped", "Stay stationary", "Do not move", "Hold your position", "Stay put",
                "Keep the vehicle still", "Wait here", "Remain in place"],
    "stop": ["Stop now", "Halt immediately", "Come to a stop", "Brake to a stop", "Stop the car",
             "Bring the vehicle to a halt", "Stop right here"],
}
REASONS = {
    "decelerate": ["to stay behind the {object}", "to stay behind the {object} {distance}",
                   "due to the {object} intersecting your path", "to drive according to the speed limit",
                   "because the traffic light is yellow", "to keep a safe distance to the {object}",
                   "because the {object} is braking", "for the {object} crossing the road"],
    "accelerate": ["to drive with the target speed", "to follow the {object} {distance}", "to drive through the junction",
                   "because the traffic light is green", "as the junction is clear", "to catch up with the {object}",
                   "to change to the neighbouring lane, as the gap is big enough", "since the road ahead is free"],
    "keep": ["to stay behind the {object}", "to follow the {object} {distance}", "to drive through the junction",
             "because the traffic light is green", "as the other vehicles are stopped at the junction",
             "while the {object} keeps its distance"],
    "keep_low": ["to stay behind the {object} {distance}", "due to the {object}", "to drive closer to the stationary {object}",
                 "while passing the {object}", "because of the pedestrians near the road"],
    "stopped": ["to stay behind the {object} that is stopped because of a red traffic light", "because the traffic light is red",
                "to give way to the {object}", "due to the stop sign", "until the {object} has passed",
                "to wait for a gap in the traffic"],
    "stop": ["because of the red traffic light {distance}", "for the {object} crossing your path", "at the stop sign {distance}",
             "to avoid hitting the {object}", "because the {object} cut in"],
}
ATTENTION = ["Pay attention to the {object} and brake if necessary", "Watch out for the {object}",
             "Pay attention to the {object} on the exit of the junction", "Keep an eye on the {object} {distance}",
             "Be careful, the {object} might cross your path", "Mind the {object} on the sidewalk"]
COLOURS = ["white", "black", "grey", "silver", "red", "blue", "dark blue", "green", "dark green", "yellow",
           "orange", "brown", "beige", "purple", "light blue", "dark red"]
VEHICLES = ["car", "SUV", "van", "truck", "bus", "HGV", "firetruck", "police car", "ambulance", "jeep", "small car",
            "sprinter", "motorcycle", "bicycle", "pickup truck", "taxi", "coupe", "tractor"]
SIDES = ["to the front", "to the front left", "to the front right", "on the left lane", "on the right lane",
         "in the oncoming lane", "behind the junction", "at the junction"]
AGENTS = ["pedestrian", "child", "cyclist", "walker", "group of pedestrians", "person with a stroller", "dog",
          "red traffic light", "stop sign", "construction site", "vehicle", "emergency vehicle"]
ANSWERS = [
    "The traffic light is {light}.", "There is no traffic light affecting the ego vehicle.",
    "There are {n} lanes in the same direction as the ego car.", "There are {n} lanes in the opposite direction.",
    "The ego vehicle is on lane {k}.", "The current speed limit is {limit} km/h.",
    "The important objects are the {object} and the {object}.", "The {object} is moving {motion}.",
    "The {object} is parked on the side of the road.", "Yes, the {object} is potentially crossing the path of the ego vehicle.",
    "No, the {object} is not crossing the path of the ego vehicle.", "The ego vehicle should stop at the stop sign.",
    "The ego vehicle should brake because the {object} is {distance}.", "The lane marking on the {lr} side is a {marking}.",
    "The ego vehicle is allowed to change lanes to the {lr}.", "The ego vehicle is at a junction.",
    "The ego vehicle is not at a junction.", "There are {n} pedestrians.", "The {object} is going {motion}.",
    "Watch out for the {lr} lane and the oncoming traffic.", "There is an obstacle on the current road: the {obstacle}.",
]
LIGHTS = ["red", "green", "yellow", "off"]
MOTIONS = ["straight", "to the left", "to the right", "towards the junction", "away from the ego vehicle", "slowly forward"]
MARKINGS = ["solid white line", "broken white line", "solid yellow line", "double solid yellow line", "curb", "broken yellow line"]


class PhraseSplit:
    """Every phrase list cut into a training part (3/4) and a held-out part (1/4), seeded."""

    def __init__(self, seed: int = 0, held_out: float = 0.25):
        rng = random.Random(seed)
        self.parts = {}
        lists = {"route": ROUTE, "obstacle": OBSTACLES, "attention": ATTENTION, "colour": COLOURS, "vehicle": VEHICLES,
                 "side": SIDES, "agent": AGENTS, "answer": ANSWERS, "motion": MOTIONS, "marking": MARKINGS,
                 **{f"speed.{k}": v for k, v in SPEED.items()}, **{f"reason.{k}": v for k, v in REASONS.items()}}
        for name, phrases in lists.items():
            shuffled = list(phrases)
            rng.shuffle(shuffled)
            cut = max(1, round(len(shuffled) * held_out))
            self.parts[name] = {"held-out": shuffled[:cut], "train": shuffled[cut:], "all": list(phrases)}

    def pick(self, rng: random.Random, name: str, split: str) -> str:
        return rng.choice(self.parts[name][split])


def utterances(count: int, split: str, seed: int, phrase_seed: int = 0, vqa_share: float = 0.3):
    """`count` utterances of `split` ("all", "train" or "held-out"): commentary, and VQA answers at `vqa_share`."""
    phrases, rng = PhraseSplit(phrase_seed), random.Random(seed)

    def pick(name):
        return phrases.pick(rng, name, split)

    def fill(text):
        while "{" in text:
            text = text.replace("{object}", cause_object(), 1).replace("{obstacle}", pick("obstacle"), 1)
            text = text.replace("{distance}", f"{rng.choice(['in', 'at'])} {rng.uniform(2, 40):.1f} meters", 1)
            text = (text.replace("{light}", rng.choice(LIGHTS), 1).replace("{n}", str(rng.randint(1, 4)), 1)
                    .replace("{k}", str(rng.randint(0, 3)), 1).replace("{limit}", str(rng.choice([30, 40, 50, 60, 80, 100])), 1)
                    .replace("{motion}", pick("motion"), 1).replace("{lr}", rng.choice(["left", "right"]), 1)
                    .replace("{marking}", pick("marking"), 1))
        return text

    def cause_object():
        if rng.random() < 0.6:
            return f"{pick('colour')} {pick('vehicle')} that is {pick('side')}"
        return pick("agent")

    for _ in range(count):
        if rng.random() < vqa_share:
            yield fill(pick("answer"))
            continue
        action = rng.choice(list(SPEED))
        speed = pick(f"speed.{action}")
        reason = f" {pick(f'reason.{action}')}" if rng.random() < 0.8 else ""
        note = f" {pick('attention')}." if rng.random() < 0.25 else ""
        yield fill(f"{pick('route')}. {speed}{reason}.{note}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", choices=("all", "train", "held-out"), required=True)
    parser.add_argument("--count", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=0, help="draws the utterances")
    parser.add_argument("--phrase-seed", type=int, default=0, help="draws the train/held-out phrase split")
    args = parser.parse_args()
    for line in utterances(args.count, args.split, args.seed, args.phrase_seed):
        print(line)


if __name__ == "__main__":
    main()
