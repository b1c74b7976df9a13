"""Typed schema of a study protocol file. Every number of the task model lives here, with its unit.

Unknown keys are refused (``extra="forbid"``) so that a misspelt parameter fails loading instead of
silently keeping its default.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Road(_Strict):
    lanes: int = Field(2, ge=2, le=2, description="number of lanes (the task is a two-lane swap)")
    lane_width_m: float = Field(4.0, gt=0, description="lane width w [m]")
    run_out_m: float = Field(60.0, ge=10, description="SUMO road beyond the end, where cars leave [m]")
    run_in_m: float = Field(30.0, ge=10, description="SUMO road behind the start [m]")


class Car(_Strict):
    length_m: float = Field(5.0, gt=0, description="car length L [m]")
    width_m: float = Field(1.8, gt=0, description="car width W [m]")


class Dynamics(_Strict):
    dt_s: float = Field(0.2, gt=0, description="simulation step [s]")
    v_max_mps: float = Field(30.0, gt=0, description="maximum longitudinal speed [m/s]")
    v_lat_mps: float = Field(3.0, gt=0, description="lateral speed while turning [m/s]")
    accel_mps2: float = Field(2.0, gt=0, description="acceleration of accelerate / decelerate [m/s^2]")


class Reward(_Strict):
    gamma: float = Field(0.3, ge=0, le=1, description="weight of the sublane term in the goal lane")
    collision: float = Field(-10.0, le=0, description="reward of both agents at a colliding state")


class Planner(_Strict):
    mode: Literal["exact", "paper"] = "exact"
    horizon_steps: int = Field(6, ge=1, le=10, description="planning horizon N in planner steps")
    step_s: float = Field(1.0, gt=0, description="duration of one planner step [s]")
    budget_s: float = Field(0.2, gt=0, description="time budget of one planner call [s]")
    tie_breaking: Literal["random", "first"] = Field(
        "random", description="how one of several optimal first robot actions is chosen"
    )
    tie_tolerance: float = Field(1e-9, ge=0, description="values within this are equal")
    safety: Literal["none", "one-step", "viable"] = Field(
        "viable", description="safety layer over the robot's first action: none (the planner as published), "
        "one-step or viable (server/planning/safety.py)"
    )


class Responsibility(_Strict):
    """The numbers of the rules of responsibility (docs/task_model.md, "Who caused a collision"): who
    caused a collision (server/sim/attribution.py) and what the robot's safety layer keeps
    (server/planning/safety.py). The accelerations are the task model's one `dynamics.accel_mps2`."""

    response_time_s: float = Field(1.0, ge=0, le=5, description="response time rho: how long a driver takes "
                                   "to answer another car's cut-in or braking [s]")
    lookahead_s: float = Field(2.0, gt=0, le=10, description="the robot's proper response looks this far ahead "
                               "for a human closing on it, the human holding its observed action [s]")


ADAPTIVE_RULES = ("complement", "match", "fixed")


class Adaptive(_Strict):
    """A robot whose alpha follows the online estimate of the human's selfishness (server/planning/
    estimator.py): `complement` alpha_R = 1 - E[alpha_H], `match` alpha_R = E[alpha_H], `fixed` alpha_R =
    `alpha` whatever the estimate (a control with the estimator running)."""

    rule: Literal["complement", "match", "fixed"]
    alpha: float | None = Field(None, ge=0, le=1, description="the fixed rule's alpha (only with rule = fixed)")

    @model_validator(mode="after")
    def _fixed(self) -> Adaptive:
        if (self.rule == "fixed") != (self.alpha is not None):
            raise ValueError("an adaptive condition gives alpha exactly when its rule is fixed")
        return self

    def robot_alpha(self, mean: float) -> float:
        """The robot's alpha when the estimate's mean E[alpha_H] is `mean`."""
        if self.rule == "complement":
            return min(max(1.0 - mean, 0.0), 1.0)
        if self.rule == "match":
            return min(max(mean, 0.0), 1.0)
        return float(self.alpha)

    @property
    def label(self) -> str:
        """The condition level's name in the data and the report, e.g. `adaptive-complement`."""
        return f"adaptive-{self.rule}" + ("" if self.alpha is None else f"-{self.alpha:g}")


class Condition(_Strict):
    road_length_m: float = Field(gt=0, description="road length [m]")
    alpha: float | Literal["adaptive"] = Field(description='selfishness factor of the robot, or "adaptive"')
    rule: Literal["complement", "match", "fixed"] | None = Field(None, description="adaptive: the rule")
    fixed_alpha: float | None = Field(None, ge=0, le=1, description="adaptive, rule fixed: the alpha")

    @field_validator("alpha")
    @classmethod
    def _alpha_range(cls, v):
        if v != "adaptive" and not 0.0 <= float(v) <= 1.0:
            raise ValueError(f"alpha {v} is outside [0, 1]")
        return v

    @model_validator(mode="after")
    def _rule(self) -> Condition:
        if self.alpha != "adaptive":
            if self.rule is not None or self.fixed_alpha is not None:
                raise ValueError('rule and fixed_alpha belong to alpha = "adaptive"')
        elif self.rule is None:
            raise ValueError('alpha = "adaptive" needs a rule: complement, match or fixed')
        elif (self.rule == "fixed") != (self.fixed_alpha is not None):
            raise ValueError("an adaptive condition gives fixed_alpha exactly when its rule is fixed")
        return self

    @property
    def adaptive(self) -> Adaptive | None:
        if self.alpha != "adaptive":
            return None
        return Adaptive.model_construct(rule=self.rule, alpha=self.fixed_alpha)

    @property
    def level(self) -> float | str:
        """The robot's alpha, or the adaptive level's label: the condition's alpha factor in analyses."""
        a = self.adaptive
        return float(self.alpha) if a is None else a.label

    @property
    def key(self) -> str:
        a = self.adaptive
        return f"{self.road_length_m:g}m_a{self.alpha:g}" if a is None else f"{self.road_length_m:g}m_{a.label}"


class Conditions(_Strict):
    road_lengths_m: list[float] = Field(default=[100.0, 200.0], min_length=1)
    alphas: list[float] = Field(default=[0.0, 0.2, 0.4, 0.6, 0.8, 1.0], min_length=1)
    adaptive: list[Adaptive] = Field(default=[], description="adaptive robots, each crossed with every road length")
    # Who drives the other car (issue 29): the robot (the paper) or another participant ("human": the
    # pair's drive, [pairing]). A factor of its own, drawn on a stream of its own (study_protocol/schedule.py)
    # and not crossed into `all()`: a human-partner trial keeps its drawn condition, whose alpha is the robot's
    # should the trial fall back to it. Left out of the canonical JSON while ["robot"] (loader.py).
    partners: list[Literal["robot", "human"]] = Field(
        default=["robot"], min_length=1, description='who drives the other car: "robot" (the paper) and/or '
        '"human" (another participant, paired in the lobby: [pairing])')

    @field_validator("road_lengths_m")
    @classmethod
    def _positive_lengths(cls, values: list[float]) -> list[float]:
        for v in values:
            if v <= 0:
                raise ValueError(f"road length {v} m is not positive")
        if len(set(values)) != len(values):
            raise ValueError("road lengths repeat")
        return values

    @field_validator("alphas")
    @classmethod
    def _alphas_in_range(cls, values: list[float]) -> list[float]:
        for v in values:
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"alpha {v} is outside [0, 1]")
        if len(set(values)) != len(values):
            raise ValueError("alphas repeat")
        return values

    @field_validator("partners")
    @classmethod
    def _partners_distinct(cls, values: list[str]) -> list[str]:
        if len(set(values)) != len(values):
            raise ValueError("conditions.partners repeat")
        return values

    @field_validator("adaptive")
    @classmethod
    def _adaptive_distinct(cls, values: list[Adaptive]) -> list[Adaptive]:
        labels = [a.label for a in values]
        if len(set(labels)) != len(labels):
            raise ValueError("adaptive conditions repeat")
        return values

    def all(self) -> list[Condition]:
        """The full factorial design, road length major; per road the fixed alphas, then the adaptive ones."""
        out = []
        for r in self.road_lengths_m:
            out += [Condition(road_length_m=r, alpha=a) for a in self.alphas]
            out += [Condition(road_length_m=r, alpha="adaptive", rule=a.rule, fixed_alpha=a.alpha)
                    for a in self.adaptive]
        return out

    def levels(self) -> list[float | str]:
        """The alpha factor's levels: the fixed alphas, then the adaptive labels."""
        return [float(a) for a in self.alphas] + [a.label for a in self.adaptive]


class Estimator(_Strict):
    """The robot's online estimate of the human's selfishness alpha_H (server/planning/estimator.py)."""

    grid: list[float] = Field(default=[i / 10 for i in range(11)], min_length=2,
                              description="the alpha_H values of the posterior, increasing, in [0, 1]")
    prior: list[float] | None = Field(None, description="prior weight of each grid value (None: uniform)")
    beta: float = Field(20.0, gt=0, description="rationality of the Boltzmann likelihood [1/reward]")
    update_every_ticks: int | None = Field(None, ge=1, le=50, description="simulation steps between updates "
                                           "(None: one planner step)")
    horizon_steps: int | None = Field(None, ge=1, le=10, description="planning horizon of Q (None: the planner's)")

    @model_validator(mode="after")
    def _grid(self) -> Estimator:
        steps = zip(self.grid, self.grid[1:], strict=False)
        if any(not 0.0 <= g <= 1.0 for g in self.grid) or any(b <= a for a, b in steps):
            raise ValueError("estimator.grid must increase within [0, 1]")
        if self.prior is not None:
            if len(self.prior) != len(self.grid):
                raise ValueError("estimator.prior needs one weight per grid value")
            if any(p < 0 for p in self.prior) or sum(self.prior) <= 0:
                raise ValueError("estimator.prior weights must be non-negative and not all 0")
        return self


class Schedule(_Strict):
    trials: int = Field(18, ge=1, le=200, description="analysed trials per participant")
    assignment: Literal["uniform", "balanced"] = Field(
        "uniform",
        description="uniform: each trial drawn uniformly from the conditions (the paper); "
        "balanced: every condition equally often (as far as the count allows), order shuffled",
    )
    practice_trials: int = Field(1, ge=0, le=5, description="practice trials before the analysed ones")
    practice_condition: Condition = Condition(road_length_m=200.0, alpha=0.6)


VIEWS = ("top-down", "first-person", "vr")
PARTNERS = ("robot", "human")
# what a participant's trial row says of the other car's driver: the robot, another participant, or the
# robot because no partner came within [pairing] timeout_s (a human-partner trial fallen back)
PARTNER_KINDS = ("robot", "human", "fallback")
DEFAULT_CONSENT_NOTICE = "Another participant, a real person, may drive the other car in some of your drives."


class Pairing(_Strict):
    """Human-partner trials (`[conditions] partners` with "human", issue 29): two participants who reach
    such a trial are paired in the server's lobby (server/runtime/lobby.py) and drive one world, one car
    each; the second to arrive drives the "robot" car. Practice trials are always with the robot."""

    design: Literal["within", "between"] = Field(
        "within", description="within: each participant drives with every partner kind of conditions.partners, "
        "balanced over their analysed trials; between: each participant has one partner kind for all "
        "analysed trials, balanced over participants in join order")
    timeout_s: float = Field(60.0, gt=0, le=3600, description="a participant waits this long in the lobby "
                             "for a partner; then the trial is driven with the robot (recorded: fallback) [s]")
    on_partner_lost: Literal["robot", "abort"] = Field(
        "robot", description="a partner who disconnects (past partner_grace_s) or withdraws mid-drive: robot, the "
        "robot planner drives their car from that tick on and the other participant drives on; abort, the "
        "drive is stored aborted and both go on to their next trial")
    partner_grace_s: float = Field(
        15.0, ge=0, le=600, description="how long the pair's drive waits, paused, for a participant whose socket "
        "dropped (at most trial.grace_period_s) before on_partner_lost applies [s]")
    # The consent text must tell participants that another person may drive the other car: each offered
    # language's consent text must contain its sentence here (checked at load; "en" has a default).
    consent_notice: dict[str, str] = Field(
        default_factory=lambda: {"en": DEFAULT_CONSENT_NOTICE},
        description="per language, the sentence the consent text must contain (another person may drive the "
        "other car)")


class FirstPerson(_Strict):
    """What the driver's seat shows (web/common/firstperson.js): a windscreen, and either side windows
    beside it (a three-screen driving simulator's layout) or a glance over the shoulder on a key, or
    both, so that a car alongside (every drive starts side by side) can be seen."""

    windscreen_fov_deg: float = Field(
        70.0, ge=40.0, le=120.0, description="horizontal field of view of the windscreen picture [deg]")
    side_windows: bool = Field(
        True, description="draw the left and right side windows beside the windscreen (each covering the "
        "directions from the windscreen's edge to behind abeam)")
    glance: bool = Field(
        True, description="holding A (D) turns the driver's head over the left (right) shoulder; the "
        "glances are counted in the trial's client measurements")


class View(_Strict):
    """How the participant sees the road: the top-down canvas (the paper) or the first-person WebGL view
    from the driver's seat (web/common/firstperson.js). Fixed for the study, or a factor of the design."""

    design: Literal["fixed", "between", "within"] = Field(
        "fixed", description="fixed: every trial in views[0]; between: each participant drives all trials in one "
        "view, balanced over participants in join order; within: each participant drives every view, "
        "balanced within the participant alongside the conditions")
    views: list[Literal["top-down", "first-person", "vr"]] = Field(
        default=["top-down"], min_length=1, description="the view(s) of the study")
    first_person: FirstPerson = FirstPerson()
    sound: bool = Field(
        False, description="engine sound (pitch from the participant's speed) and the indicator's tick, "
        "through the Web Audio API, in every view")

    @model_validator(mode="after")
    def _views(self) -> View:
        if len(set(self.views)) != len(self.views):
            raise ValueError("view.views repeat")
        if self.design == "fixed" and len(self.views) != 1:
            raise ValueError("view.design 'fixed' takes exactly one view")
        if self.design != "fixed" and len(self.views) < 2:
            raise ValueError(f"view.design {self.design!r} needs two views")
        return self

    @property
    def uses_first_person(self) -> bool:
        return "first-person" in self.views


class StartState(_Strict):
    human_speed_mps: float = Field(15.0, ge=0)
    robot_speed_mean_mps: float = Field(15.0, ge=0)
    robot_speed_sd_mps: float = Field(3.0, ge=0)
    robot_speed_min_mps: float = Field(5.0, ge=0)
    robot_speed_max_mps: float = Field(25.0, ge=0)
    lanes: Literal["uniform"] = "uniform"
    robot_palette: list[str] = Field(
        default=["#d62728", "#1f77b4", "#248a24", "#9467bd", "#c85a00", "#00838f"], min_length=1
    )
    human_colour: str = "#f2f2f2"

    @model_validator(mode="after")
    def _bounds(self) -> StartState:
        if self.robot_speed_min_mps > self.robot_speed_max_mps:
            raise ValueError("robot_speed_min_mps exceeds robot_speed_max_mps")
        return self


class Trial(_Strict):
    time_cap_s: float = Field(40.0, gt=0, description="a trial ends after this time [s]")
    countdown_s: int = Field(3, ge=0, le=10, description="3-2-1 countdown before a trial starts [s]")
    grace_period_s: float = Field(60.0, ge=0, description="a dropped trial can resume within this [s]")
    tick_hz: float = Field(5.0, gt=0, description="frames per second streamed to the page")


class Option(_Strict):
    value: int
    label: str


class Question(_Strict):
    id: str
    text: str
    help: str = ""
    options: list[Option] = Field(min_length=2)


class Texts(_Strict):
    """Markdown files beside the protocol file."""

    consent: str = "consent.md"
    instructions: str = "instructions.md"
    debrief: str = "debrief.md"
    screened_out: str = Field("screened_out.md", description="shown to a participant screened out by [eligibility] "
                              "(read only when the protocol has eligibility rules)")


class Crowdsourcing(_Strict):
    external_id_param: str = Field("PROLIFIC_PID", description="URL parameter holding the external id")
    completion_url: str = Field("", description="redirect after the debrief ('' for none)")
    completion_code: str = Field("", description="fixed completion code ('' to generate one each)")


class Eligibility(_Strict):
    """Who may take part, judged on the demographics answers. A participant who does not meet a rule
    is screened out right after the demographics: shown `texts.screened_out`, never driving. A rule
    left out (None) accepts every answer."""

    driving_licence: bool | None = Field(None, description="the answer required to 'Do you hold a driving licence?'")
    age_min: int | None = Field(None, ge=0, description="youngest age taken [years]")
    age_max: int | None = Field(None, ge=0, description="oldest age taken [years]")
    completion_code: str = Field("", description="fixed code shown when screened out ('' to generate one "
                                 "each, marked apart from the completion codes); must differ from "
                                 "crowdsourcing.completion_code")
    completion_url: str = Field("", description="redirect after the screened-out text ('' for none); may hold {code}")

    @property
    def active(self) -> bool:
        return self.driving_licence is not None or self.age_min is not None or self.age_max is not None

    def unmet(self, *, age: int, driving_licence: bool) -> str | None:
        """Why answers do not meet the rules (None: they do)."""
        if self.driving_licence is not None and driving_licence != self.driving_licence:
            return "holds a driving licence" if driving_licence else "no driving licence"
        if self.age_min is not None and age < self.age_min:
            return f"younger than {self.age_min}"
        if self.age_max is not None and age > self.age_max:
            return f"older than {self.age_max}"
        return None

    @model_validator(mode="after")
    def _ages(self) -> Eligibility:
        if self.age_min is not None and self.age_max is not None and self.age_min > self.age_max:
            raise ValueError("age_min exceeds age_max")
        return self


class Exclusions(_Strict):
    require_driving_licence: bool = True
    include_simulated: bool = False
    min_fps: float | None = Field(None, gt=0, le=1000, description="a trial whose page drew fewer frames per "
                                  "second (median) is excluded (None: no rule; the client's measurements)")
    max_blur_s: float | None = Field(None, ge=0, le=86400, description="a trial during which the page was out of "
                                     "focus or hidden for longer is excluded [s] (None: no rule)")


class Rights(_Strict):
    """A participant's rights: what a withdrawal does to their data."""

    on_withdraw: Literal["delete", "flag"] = Field(
        "delete", description="delete: the participant's answers, trials, ticks and events are deleted (an audit "
        "row without the data stays); flag: kept in the database, flagged withdrawn, never exported or analysed")


class Recruitment(_Strict):
    max_completed: int | None = Field(None, ge=1, le=1_000_000, description="the study admits no new participant "
                                      "once this many have completed it (None: no quota)")


# Licences the archive can name by their SPDX id alone (datapackage.json's `licenses`: name, path, title).
KNOWN_LICENCES: dict[str, tuple[str, str]] = {
    "CC-BY-4.0": ("https://creativecommons.org/licenses/by/4.0/", "Creative Commons Attribution 4.0 International"),
    "CC-BY-SA-4.0": ("https://creativecommons.org/licenses/by-sa/4.0/",
                     "Creative Commons Attribution Share-Alike 4.0 International"),
    "CC0-1.0": ("https://creativecommons.org/publicdomain/zero/1.0/", "Creative Commons Zero v1.0 Universal"),
    "ODbL-1.0": ("https://opendatacommons.org/licenses/odbl/1-0/", "Open Data Commons Open Database License v1.0"),
    "PDDL-1.0": ("https://opendatacommons.org/licenses/pddl/1-0/",
                 "Open Data Commons Public Domain Dedication & License 1.0"),
}
CONTRIBUTOR_ROLES = ("author", "publisher", "maintainer", "wrangler", "contributor")  # Data Package v1's roles


class Contributor(_Strict):
    """A person (or organisation) credited in the study archive's datapackage.json and dataset_description.json."""

    name: str = Field(min_length=1, pattern=r"\S", description="the contributor's name as cited")
    role: Literal["author", "publisher", "maintainer", "wrangler", "contributor"] = Field(
        "author", description="the role (the Frictionless Data Package's contributor roles)")
    orcid: str | None = Field(None, pattern=r"^\d{4}-\d{4}-\d{4}-\d{3}[\dX]$",
                              description="ORCID iD, 16 digits as 0000-0002-1825-0097 (None: none)")
    email: str | None = Field(None, pattern=r"^[^@\s]+@[^@\s]+\.[^@\s]+$", description="e-mail address (None: none)")
    organisation: str | None = Field(None, min_length=1, description="affiliation (None: none)")


class Dataset(_Strict):
    """How the study's data are published: the study archive's licence, version, DOI and contributors
    (server/db/archive.py). Optional: a protocol without it gets these defaults, and keeps its hash
    (study_protocol/loader.py, `protocol_json`)."""

    licence: str = Field("CC-BY-4.0", min_length=1, pattern=r"^[A-Za-z0-9][A-Za-z0-9.+-]*$",
                         description="the data's licence as an SPDX id, e.g. CC-BY-4.0, CC0-1.0")
    licence_path: str = Field("", description="URL of the licence text ('' for a known SPDX id's own: "
                              f"{', '.join(KNOWN_LICENCES)})")
    licence_title: str = Field("", description="the licence's title ('' for a known SPDX id's own)")
    version: str = Field("1.0.0", pattern=r"^\d+\.\d+\.\d+(?:[-+][0-9A-Za-z.-]+)?$",
                         description="the dataset's version (semantic versioning: MAJOR.MINOR.PATCH), not the "
                         "software's")
    doi: str | None = Field(None, pattern=r"^10\.\d{4,9}/\S+$", description="the dataset's DOI, e.g. "
                            "10.5281/zenodo.1234567, without https://doi.org/ (None: none yet)")
    contributors: list[Contributor] = Field(default_factory=list, description="who made the dataset, in order")

    @model_validator(mode="after")
    def _licence(self) -> Dataset:
        if self.licence not in KNOWN_LICENCES and not self.licence_path:
            raise ValueError(f"licence {self.licence!r} is not one of {', '.join(KNOWN_LICENCES)}: give "
                             "licence_path (the URL of its text)")
        return self

    @property
    def licence_url(self) -> str:
        return self.licence_path or KNOWN_LICENCES[self.licence][0]

    @property
    def licence_name(self) -> str:
        if self.licence_title:
            return self.licence_title
        return KNOWN_LICENCES[self.licence][1] if self.licence in KNOWN_LICENCES else self.licence


# The report's tests by their stats.json keys (analysis/results.py, whose module docstring lists them):
# a preregistration's planned tests name these. `report_tests` spells them out for one protocol.
AGENTS_TESTED = ("human", "robot")


def _alpha_key(a: float) -> str:
    return repr(round(float(a), 9))  # analysis.results.alpha_key


class Preregistration(_Strict):
    """What was planned before the data came in (the study archive's preregistration.md, frozen with the
    protocol when the study is created). Optional: left out of the canonical JSON while unset
    (study_protocol/loader.py, `protocol_json`). The exclusions the analysis enforces stay the protocol's
    [exclusions]; `exclusion_rules` is the text that states them (and any judged by hand)."""

    hypotheses: str = Field(min_length=1, pattern=r"\S", description="the hypotheses, as text (Markdown)")
    planned_tests: list[str] = Field(min_length=1, description="the confirmatory tests, each a key of the "
                                     "report's stats.json (report_tests lists them); every other test is "
                                     "exploratory")
    exclusion_rules: str = Field("", description="the exclusion rules as text ('' : the protocol's "
                                 "[exclusions] only)")
    sample_size: int | None = Field(None, ge=1, le=1_000_000, description="the planned number of participants N")
    power: float | None = Field(None, gt=0, lt=1, description="the power the sample size was chosen for")
    alpha: float | None = Field(None, gt=0, lt=1, description="the significance level of the planned tests")
    power_analysis: str = Field("", description="how N was chosen, as text (e.g. `merge-study power`'s output)")

    @field_validator("planned_tests")
    @classmethod
    def _distinct(cls, values: list[str]) -> list[str]:
        if len(set(values)) != len(values):
            raise ValueError("planned_tests repeat a test")
        return values


LANGUAGE_TAG = r"^[a-z]{2,3}(-[A-Za-z0-9]{2,8})*$"  # a BCP 47 tag, e.g. "en", "de", "ja", "pt-BR"
TEXT_KEYS = ("consent", "instructions", "debrief", "screened_out")


class QuestionWording(_Strict):
    """One question in another language: its text, help and the options' labels, in the options' order."""

    text: str = Field(min_length=1)
    help: str = ""
    labels: list[str] = Field(min_length=2, description="the options' labels, in the order of the question's options")


class Languages(_Strict):
    """The languages a participant may take the study in (the participant's pages: the server's message
    catalogues, server/i18n/; the protocol's texts: `<text>.<lang>.md` beside each text, e.g. consent.de.md,
    and the questionnaire's wording in `questionnaire.<lang>.<question id>`). The plain files and the
    [[questionnaire]] are in `source`. Optional: left out of the canonical JSON while unset (then the
    study is in English only, as before the section existed)."""

    offered: list[str] = Field(min_length=1, description="the languages offered (BCP 47 tags, e.g. [\"en\", \"de\", "
                               "\"ja\"]); one only: the study's fixed language")
    default: str | None = Field(None, description="the language of a participant whose link and browser ask for "
                                "none of the offered (None: the first offered)")
    source: str = Field("en", pattern=LANGUAGE_TAG, description="the language of the plain text files and the "
                        "[[questionnaire]]")
    questionnaire: dict[str, dict[str, QuestionWording]] = Field(
        default_factory=dict, description="{language: {question id: wording}} for every offered language but `source`")

    @field_validator("offered")
    @classmethod
    def _tags(cls, values: list[str]) -> list[str]:
        import re

        bad = [v for v in values if not re.match(LANGUAGE_TAG, v)]
        if bad:
            raise ValueError(f"not a language tag (BCP 47, e.g. \"de\" or \"pt-BR\"): {', '.join(map(repr, bad))}")
        if len(set(values)) != len(values):
            raise ValueError("a language is offered twice")
        return values

    @model_validator(mode="after")
    def _default(self) -> Languages:
        if self.default is not None and self.default not in self.offered:
            raise ValueError(f"default {self.default!r} is not one of offered {self.offered}")
        if self.source in self.questionnaire:  # (wording of a language not offered is kept, unused)
            raise ValueError(f"questionnaire.{self.source}: the source language's wording is [[questionnaire]]'s")
        return self

    @property
    def default_language(self) -> str:
        return self.default or self.offered[0]

    @property
    def translated(self) -> list[str]:
        """The offered languages whose texts are not the plain files."""
        return [lang for lang in self.offered if lang != self.source]


class StudyInfo(_Strict):
    name: str
    description: str = ""


class Protocol(_Strict):
    """A whole study protocol. The defaults are the paper's, as docs/task_model.md reads it."""

    study: StudyInfo
    road: Road = Road()
    car: Car = Car()
    dynamics: Dynamics = Dynamics()
    reward: Reward = Reward()
    planner: Planner = Planner()
    responsibility: Responsibility = Responsibility()
    conditions: Conditions = Conditions()
    estimator: Estimator = Estimator()
    schedule: Schedule = Schedule()
    start: StartState = StartState()
    trial: Trial = Trial()
    view: View = View()
    questionnaire: list[Question] = Field(min_length=1)
    texts: Texts = Texts()
    crowdsourcing: Crowdsourcing = Crowdsourcing()
    exclusions: Exclusions = Exclusions()
    eligibility: Eligibility = Eligibility()
    rights: Rights = Rights()
    recruitment: Recruitment = Recruitment()
    # None (left out): the defaults, `Dataset()`. Left out of the canonical JSON while None, so the protocols
    # stored before the section existed keep their hashes (study_protocol/loader.py, `protocol_json`).
    dataset: Dataset | None = None
    # None (left out): no preregistration; left out of the canonical JSON while None, like `dataset`.
    preregistration: Preregistration | None = None
    # None (left out): English only (the plain texts and [[questionnaire]]); left out of the canonical JSON
    # while None, like `dataset`.
    languages: Languages | None = None
    # None (left out): the defaults, `Pairing()`, used only when conditions.partners has "human"; left out of
    # the canonical JSON while None, like `dataset`.
    pairing: Pairing | None = None
    # Markdown contents, filled in by the loader from `texts`; not written in the TOML file.
    text_content: dict[str, str] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _consistent(self) -> Protocol:
        pc = self.schedule.practice_condition
        if pc.road_length_m not in self.conditions.road_lengths_m:
            raise ValueError(
                f"schedule.practice_condition.road_length_m {pc.road_length_m:g} is not one of "
                f"conditions.road_lengths_m {self.conditions.road_lengths_m}"
            )
        if pc.level not in self.conditions.levels():
            raise ValueError(
                f"schedule.practice_condition.alpha {pc.level} is not one of the conditions' alpha levels "
                f"{self.conditions.levels()}"
            )
        ids = [q.id for q in self.questionnaire]
        if len(set(ids)) != len(ids):
            raise ValueError("questionnaire ids repeat")
        steps = self.planner.step_s / self.dynamics.dt_s
        if abs(steps - round(steps)) > 1e-9:
            raise ValueError("planner.step_s must be a whole number of dynamics.dt_s")
        if self.car.width_m >= self.road.lane_width_m:
            raise ValueError("car.width_m must be smaller than road.lane_width_m")
        el, cs = self.eligibility, self.crowdsourcing
        if el.completion_code and el.completion_code == cs.completion_code:
            raise ValueError("eligibility.completion_code must differ from crowdsourcing.completion_code "
                             "(a screened-out participant's code must tell them apart)")
        if el.completion_url and el.completion_url == cs.completion_url and "{code}" not in el.completion_url:
            raise ValueError("eligibility.completion_url must differ from crowdsourcing.completion_url "
                             "(or carry {code})")
        if self.languages is not None:
            for lang in self.languages.translated:
                wording = self.languages.questionnaire.get(lang, {})
                for q in self.questionnaire:
                    if q.id not in wording:
                        raise ValueError(f"languages.questionnaire.{lang}.{q.id}: the wording of question {q.id!r} in "
                                         f"{lang!r} is missing (the protocol offers {lang!r})")
                    if len(wording[q.id].labels) != len(q.options):
                        raise ValueError(f"languages.questionnaire.{lang}.{q.id}.labels: {len(wording[q.id].labels)} "
                                         f"labels for {len(q.options)} options")
                unknown = [qid for qid in wording if qid not in {q.id for q in self.questionnaire}]
                if unknown:
                    raise ValueError(f"languages.questionnaire.{lang}: no question {', '.join(map(repr, unknown))}")
        self._check_pairing()
        if self.preregistration is not None:
            allowed = report_tests(self)
            unknown = [t for t in self.preregistration.planned_tests if t not in allowed]
            if unknown:
                raise ValueError(f"preregistration.planned_tests: {', '.join(repr(t) for t in unknown)} "
                                 f"{'is' if len(unknown) == 1 else 'are'} not one of the report's tests; the "
                                 f"allowed ones are: {', '.join(allowed)}")
        return self

    def _check_pairing(self) -> None:
        """Human partners need a consent text that says so (in every offered language) and, between
        participants, both partner kinds; [pairing] without human partners is a mistake."""
        partners = self.conditions.partners
        if "human" not in partners:
            if self.pairing is not None:
                raise ValueError('pairing: is set but conditions.partners has no "human"')
            return
        pairing = self.pairing_settings
        if pairing.design == "between" and len(partners) < 2:
            raise ValueError('pairing.design "between" needs both partner kinds in conditions.partners')
        if pairing.partner_grace_s > self.trial.grace_period_s:
            raise ValueError(f"pairing.partner_grace_s {pairing.partner_grace_s:g} exceeds trial.grace_period_s "
                             f"{self.trial.grace_period_s:g}")
        if not self.text_content:  # a protocol built in code, without its texts: nothing to check
            return
        settings = self.language_settings
        for lang in settings.offered:
            notice = pairing.consent_notice.get(lang)
            if notice is None:
                raise ValueError(f"pairing.consent_notice.{lang}: human partners need the consent text's sentence "
                                 f"in {lang!r} (that another person may drive the other car)")
            text = self.text_in("consent", lang)
            if notice not in " ".join(text.split()):
                raise ValueError(f"texts.consent ({lang}): with human partners (conditions.partners has \"human\") "
                                 f"the consent text must tell participants that another person may drive the other "
                                 f"car: it must contain pairing.consent_notice.{lang}, {notice!r}")

    @property
    def pairing_settings(self) -> Pairing:
        """The [pairing] section, or its defaults when the protocol has none."""
        return self.pairing if self.pairing is not None else Pairing()

    @property
    def human_partners(self) -> bool:
        """Whether some trials are driven with another participant (conditions.partners has "human")."""
        return "human" in self.conditions.partners

    @property
    def dataset_info(self) -> Dataset:
        """The [dataset] section, or its defaults when the protocol has none."""
        return self.dataset if self.dataset is not None else Dataset()

    @property
    def language_settings(self) -> Languages:
        """The [languages] section, or English only when the protocol has none."""
        return self.languages if self.languages is not None else Languages(offered=["en"])

    def text_in(self, key: str, lang: str | None) -> str:
        """The Markdown text `key` (consent, instructions, debrief, screened_out) in `lang` (the plain
        file's text for the source language, an unknown language or a text stored without it)."""
        if lang and lang != self.language_settings.source:
            translated = self.text_content.get(f"{key}.{lang}")
            if translated is not None:
                return translated
        return self.text_content.get(key, "")

    def questions_in(self, lang: str | None) -> list[dict]:
        """The questionnaire as the participant's page gets it, in `lang`."""
        wording = self.language_settings.questionnaire.get(lang or "", {})
        out = []
        for q in self.questionnaire:
            d = q.model_dump()
            w = wording.get(q.id)
            if w is not None:
                d["text"], d["help"] = w.text, w.help
                for opt, label in zip(d["options"], w.labels, strict=False):
                    opt["label"] = label
            out.append(d)
        return out

    @property
    def sim_steps_per_planner_step(self) -> int:
        return round(self.planner.step_s / self.dynamics.dt_s)

    def question(self, qid: str) -> Question:
        for q in self.questionnaire:
            if q.id == qid:
                return q
        raise KeyError(qid)


def report_tests(protocol: Protocol) -> list[str]:
    """The report's tests for `protocol` by their stats.json keys (analysis/results.py): per agent the
    merge-time t-tests (Student's and Welch's) of every pair of the protocol's fixed alphas (a < b; the
    report computes the paper's pair, the one asked for and every planned pair), the ANOVAs, the mixed
    model and the reward ANOVA; each question's Kruskal-Wallis test; and per adaptive condition its
    Welch's tests and Mann-Whitney tests against the fixed alphas."""
    alphas = sorted({round(float(a), 9) for a in protocol.conditions.alphas})
    out: list[str] = []
    for agent in AGENTS_TESTED:
        for i, a in enumerate(alphas):
            for b in alphas[i + 1:]:
                out += [f"{agent}_merge_ttest_{_alpha_key(a)}_vs_{_alpha_key(b)}",
                        f"{agent}_merge_welch_{_alpha_key(a)}_vs_{_alpha_key(b)}"]
        out += [f"{agent}_merge_anova_alpha", f"{agent}_merge_welch_anova_alpha", f"{agent}_reward_anova_alpha",
                f"{agent}_merge_mixedlm_alpha"]
    qcols = [f"q{i + 1}" for i in range(len(protocol.questionnaire))]
    out += [f"{q}_kruskal_alpha" for q in qcols]
    for ad in protocol.conditions.adaptive:
        out += [f"{agent}_{kind}_welch_{ad.label}_vs_fixed" for agent in AGENTS_TESTED for kind in ("merge", "reward")]
        out += [f"{q}_mannwhitney_{ad.label}_vs_fixed" for q in qcols]
    return out


def planned_pairs(protocol: Protocol) -> list[tuple[float, float]]:
    """The alpha pairs of the preregistration's planned t-tests (the report computes each)."""
    pre = protocol.preregistration
    if pre is None:
        return []
    alphas = sorted({round(float(a), 9) for a in protocol.conditions.alphas})
    pairs = [(a, b) for i, a in enumerate(alphas) for b in alphas[i + 1:]]
    wanted = {t.split("_merge_", 1)[1].split("_", 1)[1] for t in pre.planned_tests
              if "_merge_ttest_" in t or ("_merge_welch_" in t and not t.endswith(("_alpha", "_vs_fixed")))}
    return [(a, b) for a, b in pairs if f"{_alpha_key(a)}_vs_{_alpha_key(b)}" in wanted]
