"""The argument parser of ``factored-reco`` (standard library only, so ``--help`` is instant).

:func:`build_parser` declares every subcommand and its options; the argument
types read a number strictly and check it against its one declaration
(:data:`~factored_reco._validation.FIELDS`, shared with the experiments'
``--set`` fields and the Python arguments of the same name), giving one line
naming the option and what is allowed. What the values mean is the library's
to check.

Examples
--------
>>> args = build_parser().parse_args(["solve", "taxi", "--data", "d.npz", "--abstraction", "xy", "-o", "s.npz"])
>>> args.command, args.gamma, args.method
('solve', None, 'auto')
"""

from __future__ import annotations

import argparse

from factored_reco import __version__
from factored_reco._names import one_line
from factored_reco._validation import FIELDS
from factored_reco.exceptions import ParameterError

__all__ = ["build_parser", "EXPERIMENTS"]

#: The paper's experiments, by name (anything else is a model file or bundled model name).
EXPERIMENTS = ("taxi", "taxi-rainy", "navigation")


class _Parser(argparse.ArgumentParser):
    """argparse that exits 2 with one line (no usage dump) on bad arguments."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, one_line(f"{self.prog}: error: {message} (see {self.prog} --help)") + "\n")


def _typed(name: str, **changes):
    """An argparse type reading the setting ``name`` by its one declaration (:data:`FIELDS`).

    ``changes`` narrow the declared bound for this flag (``low=1`` where 0 has
    no meaning on the command line).
    """
    bound = FIELDS[name].replace(**changes) if changes else FIELDS[name]

    def parse(text: str):
        try:
            return bound.parse(text)
        except ParameterError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = name
    parse.bound = bound  # what the flag accepts (the fuzz tests read it)
    return parse


def _typed_list(name: str):
    """An argparse type of comma-separated values of the setting ``name`` (``1,5,10``)."""

    def parse(text: str):
        try:
            return list(FIELDS[name].parse_list(text))
        except ParameterError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = name
    parse.bound = FIELDS[name]
    parse.is_list = True
    return parse


def _allow_env_module_option(c) -> None:
    c.add_argument(
        "--allow-env-module",
        action="append",
        metavar="MODULE",
        help="allow importing MODULE (its code runs) to register the model's [model] env; "
        "repeatable. Without it a model file can name only environments registered by "
        "gymnasium and factored_reco",
    )


def _add_check(sub) -> None:
    """``factored-reco check``."""
    c = sub.add_parser(
        "check",
        help="validate a model file and report which abstractions are safe (with --data: on a data set)",
    )
    c.add_argument("model", metavar="MODEL", help="model file or bundled model name")
    c.add_argument(
        "--data",
        metavar="DATA",
        help="expert data set (.npz or .csv); without it, the structural report of the model alone",
    )
    c.add_argument(
        "--explore",
        action="append",
        metavar="FILE",
        help="more transitions for the data-driven tests, e.g. from collect --epsilon "
        "(repeatable); S_D stays the expert's",
    )
    c.add_argument(
        "--format", choices=("md", "json"), default="md", help="report format (default: md)"
    )
    c.add_argument("-o", "--output", metavar="OUT", help="write the report here instead of stdout")
    c.add_argument(
        "--abstraction",
        action="append",
        metavar="NAME",
        help="check only these (repeatable; default: all declared)",
    )
    c.add_argument("--suggest", action="store_true", help="also check every suggested abstraction")
    c.add_argument(
        "--strict", action="store_true", help="exit 1 when a declared abstraction is inconsistent"
    )
    c.add_argument(
        "--plot",
        metavar="DIR",
        help="draw S_D/S_P grids and relevant actions (models with [model] grid)",
    )
    c.add_argument(
        "--context",
        metavar="STATE",
        help="assignment of the non-grid variables for --plot, e.g. passenger=R,destination=G",
    )


def _add_collect(sub) -> None:
    """``factored-reco collect``."""
    c = sub.add_parser("collect", help="collect an expert data set from the model's environment")
    c.add_argument(
        "model", metavar="MODEL", help="model file or bundled model name (its [model] env is used)"
    )
    c.add_argument("--trajectories", type=_typed("trajectories"), required=True, metavar="N")
    c.add_argument("--seed", type=_typed("seed"), default=0, metavar="S")
    c.add_argument(
        "--start",
        choices=("reset", "uniform"),
        default="reset",
        help="start states: the environment's reset distribution, or uniform over the states "
        "an episode can be in (tabular models: needs the transition table P; continuous: "
        "uniform within the bounds)",
    )
    c.add_argument(
        "--max-steps",
        type=_typed("max_steps", low=1, note=""),
        metavar="K",
        help="episode cap (default: the environment's registered max_episode_steps, "
        "200 where it registers none)",
    )
    c.add_argument(
        "--epsilon",
        type=_typed("epsilon"),
        default=0.0,
        metavar="E",
        help="epsilon-greedy exploration: a uniform action with probability E (the data set's "
        "explored column marks those steps), the expert's otherwise (default 0)",
    )
    c.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="DATA",
        help="output file (.npz or .csv; - writes CSV to stdout)",
    )
    c.add_argument(
        "--minari", metavar="DATASET_ID", help="also export as a Minari data set with this id"
    )
    c.add_argument(
        "--expert",
        metavar="MODULE:FUNCTION",
        help="the expert: a callable state -> action (on the value indices of a tabular model), "
        "a class or an object with act_batch/act, imported from package.module:function (code "
        "you name here runs; a model file never names code; the current directory is searched "
        "too). Tabular models: default the optimal policy of the environment's transition table "
        "P, needed where it has none; continuous models: required",
    )
    c.add_argument(
        "--start-box",
        action="append",
        metavar="VAR=LOW:HIGH",
        help="continuous models: start with VAR uniform in [LOW, HIGH] (repeatable; the other "
        "variables as the environment's reset left them)",
    )
    c.add_argument(
        "--reset-option",
        action="append",
        metavar="KEY=VALUE",
        help="continuous models: pass KEY=VALUE to every env.reset(options=...) (repeatable), "
        "e.g. start=anywhere for the bundled continuous_taxi, low=-1.0 for MountainCar",
    )
    _allow_env_module_option(c)


def _add_solve(sub) -> None:
    """``factored-reco solve``."""
    c = sub.add_parser(
        "solve",
        help="solve the recovery MDP of one abstraction (continuous models: fit continuous RECO "
        "and save the agent)",
    )
    c.add_argument("model", metavar="MODEL")
    c.add_argument("--data", required=True, metavar="DATA")
    c.add_argument(
        "--abstraction",
        required=True,
        metavar="NAME",
        help="declared name, or variables joined by commas",
    )
    c.add_argument(
        "--gamma",
        type=_typed("gamma"),
        default=None,
        help="discount (default 0.95; continuous 0.99)",
    )
    c.add_argument("--method", choices=("auto", "bfs", "vi"), default="auto")
    c.add_argument(
        "--distance",
        choices=("l1", "density", "ensemble"),
        help="continuous models: the out-of-distribution measure (default l1)",
    )
    c.add_argument(
        "--ppo-timesteps",
        type=_typed("ppo_timesteps"),
        metavar="N",
        help="continuous models: PPO steps on the recovery simulator (default 30000)",
    )
    c.add_argument(
        "--seed", type=_typed("seed"), metavar="S", help="continuous models: seed of every learner"
    )
    c.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="RECOVERY.npz",
        help="output file (.npz): the recovery solution, or for a continuous model the agent "
        "(ContinuousReco.load)",
    )


def _add_experiment(sub) -> None:
    """``factored-reco experiment``."""
    c = sub.add_parser(
        "experiment",
        help="RECO against the baselines on any model file (tabular or continuous), or one of "
        "the paper's experiments",
        description="Tabular models: for every data size and trial, expert data from the "
        "environment (stepped through its P table where it has one, else env.step), then every "
        "agent tested from the same start states, a request answered by the expert. Continuous "
        "models: the same with continuous RECO (PPO on the recovery simulator); they need "
        "--expert. 'experiment deployment MODEL2' (tabular, with or without P): agents deployed "
        "for episodes in sequence, the expert answering each request, the '+aggregation' agents "
        "learning from its answers. Every setting is checked against the model before any work.",
    )
    c.add_argument(
        "name",
        metavar="MODEL",
        help=f"the paper's experiments: {', '.join(EXPERIMENTS)}; deployment (then MODEL2); "
        "otherwise a model file or bundled model name, tabular or continuous (a file of one of "
        "those names: write ./NAME)",
    )
    c.add_argument(
        "target",
        nargs="?",
        metavar="MODEL2",
        help="with 'deployment': the tabular model to deploy on (experiment deployment MODEL; "
        "--expert and --start as for a tabular model, with or without P)",
    )
    c.add_argument(
        "--expert",
        metavar="MODULE:FUNCTION",
        help="the expert, demonstrator and supervisor (= --set expert=...): a callable state -> "
        "action, a class or an object with act_batch/act (code you name here runs). Tabular: "
        "default the optimal policy of the environment's P table, needed where it has none; "
        "continuous: required",
    )
    c.add_argument(
        "--start",
        metavar="START",
        help="start states of the test episodes: reset (the environment's), uniform (tabular: "
        "over the states an episode can be in, needs P, for expert and test episodes, = --set "
        "start=...; continuous: within the bounds, = --set test_start=...), or for continuous "
        "models a box VAR=LOW:HIGH,... (default: tabular reset, continuous uniform)",
    )
    c.add_argument(
        "--trials",
        type=_typed("trials"),
        metavar="T",
        help="trials per data size (default: the experiment's)",
    )
    c.add_argument(
        "--trajectories",
        type=_typed_list("trajectories"),
        metavar="N1,N2,...",
        help="data sizes to sweep",
    )
    c.add_argument(
        "--episodes", type=_typed("episodes"), metavar="E", help="test episodes per trial"
    )
    c.add_argument("--seed", type=_typed("seed"), metavar="S", help="master seed")
    c.add_argument(
        "--out", metavar="DIR", help="output folder (default: results/NAME, the model's name)"
    )
    c.add_argument(
        "--n-jobs",
        type=_typed("n_jobs"),
        default=1,
        metavar="J",
        help="parallel workers (joblib; -1: all cores)",
    )
    c.add_argument(
        "--backend",
        choices=("auto", "fork", "loky", "threading", "dask"),
        default="auto",
        help="where the --n-jobs workers run: fork (forked from this process, start at once; "
        "POSIX), loky (fresh interpreters), threading, dask; auto (default): fork where it "
        "is safe, else loky",
    )
    c.add_argument(
        "--scheduler", metavar="ADDRESS", help="Dask scheduler address (with --backend dask)"
    )
    c.add_argument(
        "--quick",
        action="store_true",
        help="a reduced grid that shows the shapes in under a minute (tabular: 6 sizes x 30 "
        "trials; continuous: 1 trial per size, PPO 1024 steps, 10 test episodes; navigation: "
        "sizes 25 and 100, 1 trial, PPO 8192 steps, RECO with the L1 measure only; deployment: "
        "10 trials x 40 episodes); the summary, like the terminal, says it is a quick run",
    )
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override any field of the experiment's config (repeatable; the fields: "
        "docs/reproducing-the-paper.md, docs/continuous.md, docs/deployment.md)",
    )
    _allow_env_module_option(c)


def _add_learn_dbn(sub) -> None:
    """``factored-reco learn-dbn``."""
    c = sub.add_parser(
        "learn-dbn",
        help="learn the DBN from transitions and write it as a model file, with the evidence",
    )
    c.add_argument(
        "model",
        metavar="MODEL",
        help="model file or bundled model name (variables and actions; its [dbn] may be absent)",
    )
    c.add_argument("--data", required=True, metavar="DATA", help="expert data set (.npz or .csv)")
    c.add_argument(
        "--explore",
        action="append",
        metavar="FILE",
        help="more transitions of the environment, e.g. from collect --epsilon (repeatable)",
    )
    c.add_argument(
        "--method",
        choices=("test", "score"),
        default="test",
        help="conditional-independence tests (default) or pgmpy score-based hill climbing",
    )
    c.add_argument(
        "--score", choices=("bic", "bdeu"), default="bic", help="score of --method score"
    )
    c.add_argument(
        "--assume",
        choices=("conservative", "optimistic"),
        default="conservative",
        help="keep (default) or drop the edges the data cannot test",
    )
    c.add_argument(
        "--alpha", type=_typed("alpha"), default=0.01, metavar="A", help="test level (default 0.01)"
    )
    c.add_argument(
        "--min-count",
        type=_typed("min_count"),
        default=10,
        metavar="N",
        help="fewest transitions that vary a candidate parent for a verdict (default 10)",
    )
    c.add_argument(
        "--min-coverage",
        type=_typed("min_coverage"),
        default=0.99,
        metavar="F",
        help="share of the data's states (each visit counted) whose configuration of the "
        "parents and the candidate must be tried under the action for an absent edge to count "
        "as tested (default 0.99; 1: every configuration seen)",
    )
    c.add_argument("--seed", type=_typed("seed"), default=0, metavar="S")
    c.add_argument(
        "--failure",
        choices=("auto", "copy", "learn", "none"),
        default="auto",
        help="the failure node: copy the input's, learn it from the failure steps (the data's "
        "failed column, the model's [failure], or the default rule), or leave it undeclared "
        "(default auto: learn from the column or [failure]; else copy if declared; else learn "
        "by the default rule if the data has rewards and ends)",
    )
    c.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="LEARNED.toml",
        help="model file to write (- writes it to stdout, the summary to stderr)",
    )
    c.add_argument("--report", metavar="FILE.json", help="also write the evidence as JSON")


def _add_play(sub) -> None:
    """``factored-reco play``."""
    c = sub.add_parser(
        "play",
        help="deploy an agent in the model's environment and answer its requests at the terminal",
        description="Run an agent in the model's gymnasium environment. Where it requests, you "
        "are shown the state, why it asks and the actions, and type the action: its name (any "
        "case, or an unambiguous start; every action name is an answer, even h, help or quit) "
        "or its number (#N always means number N). Commands start with a colon, so they never "
        "collide with an action: :help for help, :quit (or Ctrl-D) to stop. Each answer is "
        "added to the agent's data, so it asks less and less.",
    )
    c.add_argument("model", metavar="MODEL", help="tabular model file or bundled model name")
    c.add_argument("--data", required=True, metavar="DATA", help="expert data set (.npz or .csv)")
    c.add_argument(
        "--agent",
        default="reco_safe",
        metavar="AGENT",
        help="reco_safe (default), reco_dynamic, imitation or reco_<abstraction>",
    )
    c.add_argument("--episodes", type=_typed("episodes"), default=1, metavar="N")
    c.add_argument(
        "--seed", type=_typed("seed"), default=0, metavar="S", help="seed of the first reset"
    )
    c.add_argument(
        "--max-steps",
        type=_typed("max_steps", low=1, note=""),
        metavar="K",
        help="cap on an episode's steps",
    )
    c.add_argument(
        "--learn",
        choices=("answer", "episode", "none"),
        default="answer",
        help="add each answer to the agent's data at once (default), after its episode, or never",
    )
    c.add_argument(
        "--gamma", type=_typed("gamma"), default=0.95, help="discount of the recovery MDPs"
    )
    c.add_argument("--greedy", action="store_true", help="imitation takes the most frequent action")
    c.add_argument(
        "--record",
        metavar="ANSWERS.npz",
        help="write every step (answers flagged supervised) as a data set",
    )
    c.add_argument(
        "--replay",
        metavar="ANSWERS.npz",
        help="answer with a recording's answers instead of asking",
    )
    c.add_argument(
        "--save-data",
        metavar="OUT.npz",
        help="write the data set with the answers added (to deploy again with --data OUT.npz)",
    )
    c.add_argument(
        "--no-takeover",
        action="store_true",
        help="while learning, answer only the requested step (default: after a request you keep "
        "control until the agent is back in its data)",
    )
    _allow_env_module_option(c)


def _add_grid_taxi(sub) -> None:
    """``factored-reco grid-taxi``."""
    c = sub.add_parser(
        "grid-taxi", help="generate a scalable grid-taxi model file (and expert data)"
    )
    c.add_argument("output", metavar="OUT.toml", help="model file to write (- for stdout)")
    c.add_argument("--width", type=_typed("width"), required=True, metavar="W")
    c.add_argument("--height", type=_typed("height"), required=True, metavar="H")
    c.add_argument(
        "--locations",
        type=_typed("locations"),
        default=4,
        metavar="P",
        help="pickup locations (default: 4)",
    )
    c.add_argument(
        "--destinations",
        type=_typed("destinations"),
        metavar="G",
        help="destinations (default: the locations)",
    )
    c.add_argument(
        "--wall-density",
        type=_typed("wall_density"),
        default=0.3,
        metavar="F",
        help="share of removable walls kept, in [0, 1] (default: 0.3)",
    )
    c.add_argument(
        "--slip",
        type=_typed("slip"),
        default=0.0,
        metavar="P",
        help="slip probability of a move (default: 0)",
    )
    c.add_argument("--seed", type=_typed("seed"), default=0, metavar="S", help="layout seed")
    c.add_argument(
        "--trajectories",
        type=_typed("trajectories", low=0, note="0: none"),
        default=0,
        metavar="N",
        help="also collect N expert episodes",
    )
    c.add_argument(
        "--data",
        metavar="OUT.npz",
        help="where the expert data goes (default: OUT with suffix .npz)",
    )
    c.add_argument("--data-seed", type=_typed("data_seed"), default=0, metavar="S")


def _add_demo(sub) -> None:
    """``factored-reco demo``."""
    c = sub.add_parser(
        "demo", help="run the main job on its defaults and print where the outputs are"
    )
    c.add_argument("--out", metavar="DIR", default="results/taxi")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``factored-reco``."""
    p = _Parser(
        prog="factored-reco", description="RECO: behavior cloning that recovers (ICAPS 2021)."
    )
    p.add_argument("--version", action="version", version=f"factored-reco {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    _add_check(sub)
    _add_collect(sub)
    _add_solve(sub)
    _add_experiment(sub)
    _add_learn_dbn(sub)
    _add_play(sub)
    _add_grid_taxi(sub)
    _add_demo(sub)
    debug = "on an error, also print the traceback (of your own code: --expert, --allow-env-module)"
    p.add_argument("--debug", action="store_true", help=debug)
    for c in sub.choices.values():  # also after the command; SUPPRESS keeps the top-level value
        c.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=debug)
    return p
