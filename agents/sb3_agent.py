"""A trained Stable-Baselines3 policy as a vs-gym agent.

Two layouts of a saved run are read. ``vs-gym train`` (:mod:`agents.experiments.training`)
saves one directory::

    RUN/model.zip         the SB3 model
    RUN/vecnormalize.pkl  the observation statistics (SB3's VecNormalize)
    RUN/config.yaml       the full training configuration, the observation transform's options

rl-zoo3 (``python -m rl_zoo3.train ... --conf-file agents/experiments/hyperparams/sac.yml``)
saves ``logs/<algo>/<ENV>_<n>/`` with ``ENV`` the env id with ``/`` made ``-``
(``vs_gym-StereoTracking-v0``)::

    RUN/ENV.zip               the final model (best_model.zip: the best evaluated one)
    RUN/ENV/vecnormalize.pkl  the observation statistics (when the file normalises)
    RUN/ENV/config.yml        the hyperparameters (env_wrapper: the observation transform)
    RUN/ENV/args.yml          the command line (algo, env, env_kwargs: the point count)

:func:`describe_run` reads a run's configuration without loading torch (for checks before any
work), :meth:`SB3Agent.load` loads it as an agent, refusing an env of another point count, and
:meth:`SB3Agent.predict` takes the environment's *raw* dict observations, as every other
agent does: it applies the same transform as :class:`vs_gym.wrappers.ServoingObservation`
(the pure function :func:`vs_gym.wrappers.servoing_observation`), then the saved
normalisation, then the policy. Stable-Baselines3 is imported only when a model is loaded.
"""

from __future__ import annotations

import inspect
import pickle
from pathlib import Path

import numpy as np

from agents.base import Agent, episode_starts
from vs_gym.validation import check_choice
from vs_gym.wrappers import DEFAULT_FEATURE_SCALE, ServoingObservation, servoing_observation

#: File names inside a run directory.
MODEL_FILE = "model.zip"
NORMALIZER_FILE = "vecnormalize.pkl"
CONFIG_FILE = "config.yaml"

#: The algorithms ``vs-gym train`` offers (and the rl-zoo3 runs this module loads).
ALGORITHMS = ("sac", "td3", "ppo")

#: Prefix of a saved policy in an agent list (``vs-gym compare --agents SB3:PATH``).
SB3_PREFIX = "SB3:"

#: rl-zoo3's names inside its run folder ``RUN/ENV.zip``, ``RUN/ENV/{config,args}.yml``.
ZOO_CONFIG_FILE, ZOO_ARGS_FILE, ZOO_BEST_MODEL = "config.yml", "args.yml", "best_model.zip"

#: The observation wrapper a policy must have been trained behind (rl-zoo3's ``env_wrapper``).
WRAPPER_NAME = "vs_gym.wrappers.ServoingObservation"


def algorithm_class(algo: str):
    """The Stable-Baselines3 class of ``algo`` (one of :data:`ALGORITHMS`)."""
    check_choice("algo", algo, ALGORITHMS)
    import stable_baselines3

    return getattr(stable_baselines3, algo.upper())


def _read_yaml(path: Path) -> dict:
    """A YAML file of a run, read safely: rl-zoo3's ``OrderedDict`` tags become dicts.

    rl-zoo3 dumps its settings with ``yaml.dump`` (Python tags); no Python object is ever
    built here: any other Python tag is kept as its tag text.
    """
    import yaml

    class RunLoader(yaml.SafeLoader):
        pass

    def ordered_dict(loader, node):
        pairs = loader.construct_sequence(node.value[0], deep=True) if node.value else []
        return {key: value for key, value in pairs}

    def python_object(loader, suffix, node):
        return f"<python/{suffix}>"

    RunLoader.add_constructor("tag:yaml.org,2002:python/object/apply:collections.OrderedDict", ordered_dict)
    RunLoader.add_multi_constructor("tag:yaml.org,2002:python/", python_object)
    try:
        content = yaml.load(path.read_text(), Loader=RunLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as error:
        raise ValueError(f"path: cannot read {str(path)!r} as YAML ({error.__class__.__name__})") from None
    if not isinstance(content, dict):
        raise ValueError(f"path: {str(path)!r} does not hold a mapping of settings")
    return content


def _env_defaults(env_id: str) -> dict:
    """The keyword defaults of a registered env (its entry point's signature, then the spec's kwargs)."""
    import gymnasium as gym

    import vs_gym  # noqa: F401  (registers the environments)

    try:
        spec = gym.spec(env_id)
    except gym.error.Error:
        raise ValueError(f"env_id: {env_id!r} is not a registered environment") from None
    creator = gym.envs.registration.load_env_creator(spec.entry_point)
    defaults = {
        name: parameter.default
        for name, parameter in inspect.signature(creator).parameters.items()
        if parameter.default is not inspect.Parameter.empty
    }
    return {**defaults, **spec.kwargs}


def _wrapper_options(env_wrapper, where: str) -> dict:
    """The keyword arguments of :class:`vs_gym.wrappers.ServoingObservation` in rl-zoo3's ``env_wrapper`` entry."""
    entries = env_wrapper if isinstance(env_wrapper, list) else [env_wrapper]
    for entry in entries:
        name, options = next(iter(entry.items())) if isinstance(entry, dict) and len(entry) == 1 else (entry, {})
        if name == WRAPPER_NAME:
            return dict(options or {})
    raise ValueError(
        f"path: the rl-zoo3 run {where!r} was not trained behind {WRAPPER_NAME} (its env_wrapper is "
        f"{env_wrapper!r}); train with the project's hyperparameter files, which name it"
    )


def _saved_timesteps(model: Path) -> int | None:
    """``num_timesteps`` from an SB3 model file's JSON part (no torch), or None if unreadable."""
    import json
    import zipfile

    try:
        with zipfile.ZipFile(model) as archive:
            return int(json.loads(archive.read("data"))["num_timesteps"])
    except (OSError, KeyError, ValueError, TypeError, zipfile.BadZipFile):
        return None


def _zoo_layout(directory: Path):
    """``(config folder, final model)`` if ``directory`` is an rl-zoo3 run folder, else None."""
    for folder in sorted(path for path in directory.iterdir() if path.is_dir()):
        if (folder / ZOO_ARGS_FILE).is_file() and (folder / ZOO_CONFIG_FILE).is_file():
            return folder, directory / f"{folder.name}.zip"
    return None


def describe_run(path) -> dict:
    """The configuration of a saved run, read without loading torch or the model.

    Parameters
    ----------
    path : str or Path
        A ``vs-gym train`` run directory (or its ``model.zip``, or its ``best/``), or an rl-zoo3
        run folder ``logs/<algo>/<ENV>_<n>`` (or a model file in it, such as
        ``best_model.zip``). A leading ``SB3:`` (the agent-list form) is ignored.

    Returns
    -------
    dict
        ``format`` (``"vs-gym train"`` or ``"rl-zoo3"``), ``run`` (the run directory),
        ``model`` (the model file), ``normalizer`` (the statistics file, or None), ``algo``,
        ``env_id``, ``points`` (dots the policy observes), ``features`` (``4 * points``),
        ``noise`` (list of noise std, px, it was trained under), ``trajectories`` and
        ``points_per_trajectory`` (of a training episode), ``seed``, ``timesteps`` (asked),
        ``trained_timesteps`` (done, or None if not recorded), ``interrupted``,
        ``observation`` (the options of :func:`vs_gym.wrappers.servoing_observation`; for
        rl-zoo3 only ``feature_scale``, the joint ranges are the env's), ``env_kwargs``
        (rl-zoo3: the env options it trained with, else None), ``residual`` (a residual run,
        ``vs-gym train --residual-on``: ``{"base": spec, "scale": ...}``, else None) and
        ``config`` (the saved configuration as read).

    Raises
    ------
    ValueError
        If ``path`` does not exist or is not a saved run (the message says what is missing),
        or names an algorithm other than those of :data:`ALGORITHMS`.
    """
    text = str(path)
    if text.startswith(SB3_PREFIX):
        text = text[len(SB3_PREFIX) :]
    given = Path(text)
    if not text or not given.exists():
        raise ValueError(f"path: no such run {text!r} (a 'vs-gym train' run directory or an rl-zoo3 run folder)")
    directory = given.parent if given.is_file() else given
    model_file = given if given.is_file() else None
    if (directory / CONFIG_FILE).is_file():
        return _describe_train_run(directory, model_file, text)
    zoo = _zoo_layout(directory)
    if zoo is not None:
        return _describe_zoo_run(directory, zoo, model_file, text)
    raise ValueError(
        f"path: {text!r} is not a saved run: a 'vs-gym train' run holds {MODEL_FILE}, {NORMALIZER_FILE} and "
        f"{CONFIG_FILE}; an rl-zoo3 run folder holds ENV.zip and ENV/{ZOO_CONFIG_FILE}, ENV/{ZOO_ARGS_FILE}"
    )


def _describe_train_run(directory: Path, model_file: Path | None, text: str) -> dict:
    missing = [name for name in (MODEL_FILE, NORMALIZER_FILE) if not (directory / name).is_file()]
    if missing:
        raise ValueError(f"path: the 'vs-gym train' run {text!r} lacks {', '.join(missing)}")
    config = _read_yaml(directory / CONFIG_FILE)
    try:
        algo, points = config["algo"], int(config["n_points"])
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"path: {str(directory / CONFIG_FILE)!r} lacks the run's algo or n_points") from None
    check_choice(f"algo of the run {text!r}", algo, ALGORITHMS)
    training = config.get("training") or {}
    return {
        "format": "vs-gym train",
        "run": str(directory),
        "model": str(model_file if model_file is not None else directory / MODEL_FILE),
        "normalizer": str(directory / NORMALIZER_FILE),
        "algo": algo,
        "env_id": config.get("env_id"),
        "points": points,
        "features": 4 * points,
        "noise": [float(value) for value in config.get("noise", [])],
        "trajectories": config.get("n_trajectories"),
        "points_per_trajectory": config.get("points_per_trajectory"),
        "seed": config.get("seed"),
        "timesteps": config.get("timesteps"),
        "trained_timesteps": training.get("trained_timesteps"),
        "interrupted": bool(config.get("interrupted", False)),
        "observation": config.get("observation"),
        "env_kwargs": None,
        "residual": config.get("residual"),
        "config": config,
    }


def _describe_zoo_run(directory: Path, zoo, model_file: Path | None, text: str) -> dict:
    folder, final_model = zoo
    model = model_file if model_file is not None else final_model
    if model.suffix != ".zip" or not model.is_file():
        raise ValueError(f"path: the rl-zoo3 run {text!r} has no model {str(model)!r} (training did not finish?)")
    hyperparams = _read_yaml(folder / ZOO_CONFIG_FILE)
    arguments = _read_yaml(folder / ZOO_ARGS_FILE)
    algo, env_id = arguments.get("algo"), arguments.get("env")
    check_choice(f"algo of the rl-zoo3 run {text!r}", algo, ALGORITHMS)
    if not isinstance(env_id, str) or not env_id.startswith("vs_gym/"):
        raise ValueError(f"path: the rl-zoo3 run {text!r} trained on {env_id!r}, not a vs_gym environment")
    wrapper = _wrapper_options(hyperparams.get("env_wrapper"), text)
    # rl-zoo3 reads env_kwargs from the file, and --env-kwargs on the command line replaces them.
    env_kwargs = dict(hyperparams.get("env_kwargs") or {})
    env_kwargs.update(arguments.get("env_kwargs") or {})
    options = {**_env_defaults(env_id), **env_kwargs}
    points = int(options["n_points"])
    normalizer = folder / NORMALIZER_FILE
    asked = arguments.get("n_timesteps")  # -n; -1: the file's n_timesteps
    return {
        "format": "rl-zoo3",
        "run": str(directory),
        "model": str(model),
        "normalizer": str(normalizer) if normalizer.is_file() else None,
        "algo": algo,
        "env_id": env_id,
        "points": points,
        "features": 4 * points,
        "noise": [float(options.get("noise_std", 0.0))],
        "trajectories": options.get("n_trajectories"),
        "points_per_trajectory": options.get("points_per_trajectory"),
        "seed": arguments.get("seed"),
        "timesteps": asked if isinstance(asked, int) and asked > 0 else hyperparams.get("n_timesteps"),
        "trained_timesteps": _saved_timesteps(model),
        "interrupted": False,
        "observation": {"feature_scale": float(wrapper.get("feature_scale", DEFAULT_FEATURE_SCALE))},
        "env_kwargs": env_kwargs,
        "residual": None,
        "config": {"hyperparams": hyperparams, "args": arguments},
    }


def check_env_matches(description: dict, env) -> None:
    """ValueError unless ``env`` is one the described run's policy can drive (same dots, same joint ranges).

    ``description`` is :func:`describe_run`'s. Noise and trajectories may differ: scoring a
    policy under other conditions than its training is a legitimate experiment.
    """
    unwrapped = getattr(env, "unwrapped", env)
    rig = getattr(unwrapped, "rig", None)
    if rig is None:
        raise ValueError(f"env must be a vs-gym servoing environment, got {env!r}")
    if rig.n_features != description["features"]:
        raise ValueError(
            f"the SB3 run {description['run']!r} was trained with {description['points']} points "
            f"({description['features']} features); this env has {rig.n_features // 4} points "
            f"({rig.n_features} features): score it at {description['points']} points"
        )
    mismatch = stage_mismatch(description, rig.stage.lower_array, rig.stage.upper_array)
    if mismatch is not None:
        raise ValueError(f"the SB3 run {description['run']!r} was trained with {mismatch}")


def stage_mismatch(description: dict, lower, upper) -> str | None:
    """How a stage's joint ranges differ from those the described run's policy observes, or None if they agree.

    The policy's observation scales the joints by the ranges it was trained with
    (``observation: {joint_lower, joint_upper}``), so it cannot drive another stage. An
    rl-zoo3 run records no ranges: it takes the env's, and nothing is refused.

    Parameters
    ----------
    description : dict
        :func:`describe_run`'s.
    lower, upper : array_like, shape (3,)
        The stage's joint ranges (mm, deg, deg).
    """
    observation = description.get("observation") or {}
    for key, value in (("joint_lower", lower), ("joint_upper", upper)):
        value = np.asarray(value, dtype=float)
        if key in observation and not np.allclose(observation[key], value):
            return f"{key} {observation[key]} (mm, deg, deg); this stage has {value.tolist()}"
    return None


#: What provenance shows for a fact a saved run does not record.
UNKNOWN = "unknown"


def _seed_list(values) -> list[int] | None:
    try:
        return [int(value) for value in values]
    except (TypeError, ValueError):
        return None


def run_provenance(description: dict) -> dict:
    """Where a saved run's policy comes from: its seeds, its budget, the machine; read without torch.

    For honest scoring (the leaderboard refuses a scoring seed the run trained or evaluated
    on): what the run's configuration records, and for older runs what follows from it, never
    a guess. ``vs-gym train`` records ``seeds``, ``machine`` and the load average since issue 12
    was finished; for a run saved before, the seeds follow from the recorded ``seed``,
    ``n_envs``, ``eval_seed``, ``eval_freq`` and ``eval_episodes`` by the rule training has
    always used (env ``i`` seeded ``seed + i``, evaluation env ``i`` ``eval_seed + i``, learning
    curve episode ``k`` ``eval_seed + k``), and the machine is unknown. An rl-zoo3 run seeds its
    ``n_envs`` training envs and ``n_eval_envs`` evaluation envs ``seed + i`` alike (its
    ``make_vec_env(seed=...)``). A ``best/`` checkpoint takes the training record of the run it
    belongs to (its parent directory).

    Parameters
    ----------
    description : dict
        :func:`describe_run`'s.

    Returns
    -------
    dict
        ``training_seeds`` and ``evaluation_seeds`` (lists of int, or None when unknown),
        ``seeds_source`` (``"recorded"``, ``"derived"`` or ``"unknown"``), ``time_limit_minutes``
        (the wall-clock budget, None for none or unknown), ``elapsed_seconds``,
        ``trained_timesteps``, ``env_steps_per_second`` (of the whole run, None if unknown),
        ``checkpoint_timesteps`` (a ``best/`` checkpoint's steps, else None), ``interrupted``,
        ``machine`` (the recorded ``machine`` mapping or None), ``torch_threads`` and
        ``load_average`` (the recorded ``training.load_average`` mapping or None).
    """
    config = description.get("config") or {}
    if description.get("format") == "rl-zoo3":
        return _zoo_provenance(description)
    run_dir = Path(description["run"])
    training = config.get("training") or {}
    checkpoint = config.get("best_timesteps")
    if not training and run_dir.name == "best" and (run_dir.parent / CONFIG_FILE).is_file():
        try:
            training = _read_yaml(run_dir.parent / CONFIG_FILE).get("training") or {}
        except ValueError:
            training = {}
    seeds = config.get("seeds")
    if isinstance(seeds, dict):
        training_seeds, evaluation_seeds = _seed_list(seeds.get("training")), _seed_list(seeds.get("evaluation"))
        source = "recorded"
    else:
        training_seeds, evaluation_seeds = _derived_seeds(config)
        source = "derived" if training_seeds is not None else UNKNOWN
    time_limit = training.get("time_limit_minutes", config.get("time_limit_minutes"))
    return {
        "training_seeds": training_seeds,
        "evaluation_seeds": evaluation_seeds,
        "seeds_source": source,
        "time_limit_minutes": time_limit,
        "elapsed_seconds": training.get("elapsed_seconds"),
        "trained_timesteps": training.get("trained_timesteps"),
        "env_steps_per_second": training.get("env_steps_per_second"),
        "checkpoint_timesteps": checkpoint,
        "interrupted": bool(config.get("interrupted", False)),
        "machine": config.get("machine") if isinstance(config.get("machine"), dict) else None,
        "torch_threads": config.get("torch_threads"),
        "load_average": training.get("load_average") if isinstance(training.get("load_average"), dict) else None,
    }


def _derived_seeds(config: dict):
    """``(training, evaluation)`` seeds of a ``vs-gym train`` run saved before they were recorded (None: unknown)."""
    try:
        seed = int(config["seed"])
        n_envs = int((config.get("hyperparams") or {})["n_envs"])
        eval_freq = int(config["eval_freq"])
        eval_seed = config.get("eval_seed")
        eval_seed = seed + 1000 if eval_seed is None else int(eval_seed)
        n_eval = max(len(config["noise"]), int(config["eval_episodes"]))
    except (KeyError, TypeError, ValueError):
        return None, None
    return [seed + index for index in range(n_envs)], ([eval_seed + k for k in range(n_eval)] if eval_freq > 0 else [])


def _zoo_provenance(description: dict) -> dict:
    arguments = (description.get("config") or {}).get("args") or {}
    hyperparams = (description.get("config") or {}).get("hyperparams") or {}
    training_seeds = evaluation_seeds = None
    try:
        seed = int(arguments["seed"])
        training_seeds = [seed + index for index in range(int(hyperparams.get("n_envs", 1)))]
        evaluation = int(arguments.get("eval_freq", 0)) > 0
        evaluation_seeds = [seed + index for index in range(int(arguments.get("n_eval_envs", 1)))] if evaluation else []
    except (KeyError, TypeError, ValueError):
        pass
    return {
        "training_seeds": training_seeds,
        "evaluation_seeds": evaluation_seeds,
        "seeds_source": "derived" if training_seeds is not None else UNKNOWN,
        "time_limit_minutes": None,
        "elapsed_seconds": None,
        "trained_timesteps": description.get("trained_timesteps"),
        "env_steps_per_second": None,
        "checkpoint_timesteps": None,
        "interrupted": False,
        "machine": None,
        "torch_threads": None,
        "load_average": None,
    }


def run_label(path, others=()) -> str:
    """A short name for a saved run that no other run in ``others`` shares.

    The run directory's name (``runs/sac_30min/model.zip`` -> ``sac_30min``; an rl-zoo3 model
    file -> its run folder's name, ``vs_gym-StereoTracking-v0_1``), lengthened by its parent
    folders, as few as needed, when another run of ``others`` has the same name
    (``a/sac`` and ``b/sac``). A leading ``SB3:`` is ignored in ``path`` and ``others``.

    Parameters
    ----------
    path : str or Path
        The run (as given to :func:`describe_run`).
    others : iterable of str or Path
        The other runs shown beside it (``path`` itself may be among them).

    Returns
    -------
    str
        Path components joined by ``/``, without the ``SB3:`` prefix.
    """

    def parts(run) -> tuple[str, ...]:
        text = str(run)
        text = text[len(SB3_PREFIX) :] if text.startswith(SB3_PREFIX) else text
        resolved = Path(text).expanduser().resolve()
        if resolved.suffix == ".zip" or resolved.is_file():
            # The run's own model (model.zip, rl-zoo3's ENV.zip beside ENV/) is the run; another
            # file of it (best_model.zip, a checkpoint) keeps its name.
            default = resolved.stem == "model" or (resolved.parent / resolved.stem).is_dir()
            resolved = resolved.parent if default else resolved.parent / resolved.stem
        return resolved.parts[1:] or (str(resolved),)

    own = parts(path)
    rivals = {other for other in map(parts, others) if other != own}
    for length in range(1, len(own) + 1):
        suffix = own[-length:]
        if all(rival[-length:] != suffix for rival in rivals):
            return "/".join(suffix)
    return "/".join(own)


def _zoo_observation_options(description: dict, env=None) -> dict:
    """The :func:`vs_gym.wrappers.servoing_observation` options of an rl-zoo3 run, from the env it drives.

    rl-zoo3 saves the wrapper's arguments, not the joint ranges the wrapper read from the env:
    they come from ``env`` if given, else from the env the run names, built with its options.
    """
    if env is None:
        import gymnasium as gym

        env = gym.make(description["env_id"], **(description["env_kwargs"] or {}))
    return ServoingObservation(
        env.unwrapped, feature_scale=description["observation"]["feature_scale"]
    ).observation_options


def load_policy(description: dict, expected_shape: tuple, what: str, device: str = "cpu"):
    """``(model, normalizer)`` of a described run; ValueError unless the model observes ``expected_shape``.

    ``what`` names the observation in the message. The normaliser is None if the run has none.
    """
    model = algorithm_class(description["algo"]).load(description["model"], device=device)
    if tuple(model.observation_space.shape) != tuple(expected_shape):
        raise ValueError(
            f"path: the model of {description['run']!r} observes shape {model.observation_space.shape}, "
            f"not the {tuple(expected_shape)} of {description['points']} points ({what})"
        )
    normalizer = None
    if description["normalizer"] is not None:
        # SB3's VecNormalize.load does the same, then attaches an env we do not need.
        with open(description["normalizer"], "rb") as file:
            normalizer = pickle.load(file)
    return model, normalizer


class SB3Agent(Agent):
    """A Stable-Baselines3 policy driven through the project's agent interface.

    Parameters
    ----------
    model : stable_baselines3.common.base_class.BaseAlgorithm
        The trained model; its observation is :func:`vs_gym.wrappers.servoing_observation`.
    observation_options : dict
        Keyword arguments of :func:`vs_gym.wrappers.servoing_observation` (joint ranges,
        feature scale) the model was trained with.
    normalizer : stable_baselines3.common.vec_env.VecNormalize, optional
        The observation statistics the model was trained with; used without updating them.
    name : str
        Name shown in results. Default ``"SB3"``.

    Notes
    -----
    The agent remembers, per environment, the previous reference's features (the
    ``desired - previous_desired`` term of the observation). It forgets it where
    ``episode_start`` is true, and when the batch size changes; with ``episode_start=None``
    only the very first observation counts as a start.
    """

    def __init__(self, model, observation_options: dict, normalizer=None, name: str = "SB3"):
        self.model = model
        self.observation_options = dict(observation_options)
        self.normalizer = normalizer
        if normalizer is not None:
            normalizer.training = False
        self.name = name
        self.config: dict = {}
        #: :func:`describe_run` of the loaded run (empty for a model built in memory).
        self.description: dict = {}
        #: Features the policy observes (None: not known, not checked).
        self.n_features: int | None = None
        self._previous_desired: np.ndarray | None = None

    @classmethod
    def load(cls, path, env=None, name: str | None = None, device: str = "cpu", context=None) -> SB3Agent:
        """Load a run saved by ``vs-gym train`` or by rl-zoo3 (see :func:`describe_run`).

        Parameters
        ----------
        path : str or Path
            The run directory or a model file in it (:func:`describe_run` lists the forms).
        env : gymnasium.Env, optional
            The environment the agent will drive: refused, before the model is loaded, if the
            policy cannot drive it (:func:`check_env_matches`: another point count or stage).
            rl-zoo3 runs take the joint ranges of their observation from it (else from the
            env their run names).
        name : str, optional
            Name shown in results; default the algorithm's, upper case (``"SAC"``).
        device : str
            Torch device for the policy. Default ``"cpu"``.
        context : agents.AgentContext, optional
            A residual run only (``vs-gym train --residual-on``): what its base knows about the
            rig (default: built from ``env``). A residual run loads as the whole
            :class:`agents.residual.ResidualAgent`, its base rebuilt from the saved spec.

        Raises
        ------
        ValueError
            If the path is not a saved run, or ``env`` does not match it.

        Notes
        -----
        The model and the statistics are pickled (as SB3 saves them): load only runs you trust.
        """
        description = describe_run(path)
        if description.get("residual"):
            from agents.residual import ResidualAgent  # the whole residual agent: base and policy

            return ResidualAgent.load(path, env=env, context=context, name=name)
        if env is not None:
            check_env_matches(description, env)
        observation_options = description["observation"]
        if description["format"] == "rl-zoo3":
            observation_options = _zoo_observation_options(description, env)
        expected = (2 * description["features"] + 3,)
        model, normalizer = load_policy(description, expected, f"behind {WRAPPER_NAME}", device=device)
        agent = cls(model, observation_options, normalizer, name=name or description["algo"].upper())
        agent.config = description["config"]
        agent.description = description
        agent.n_features = description["features"]
        return agent

    def reset(self) -> None:
        """Forget every environment's previous reference."""
        self._previous_desired = None

    def flat_observation(self, observation, episode_start=None) -> np.ndarray:
        """The normalised flat observations the policy sees, shape ``(n_envs, 2 m + 3)``.

        Updates the per-environment memory of the previous reference, as :meth:`predict` does.
        """
        flat = self.servoing_observation(observation, episode_start)
        return flat if self.normalizer is None else self.normalizer.normalize_obs(flat)

    def servoing_observation(self, observation, episode_start=None) -> np.ndarray:
        """:func:`vs_gym.wrappers.servoing_observation` of raw observations (not normalised), ``(n_envs, 2 m + 3)``.

        Updates the per-environment memory of the previous reference.
        """
        desired = np.asarray(observation["desired"], dtype=np.float64)
        batched = desired.ndim == 2
        parts = {key: np.asarray(observation[key], dtype=np.float64) for key in ("features", "joints")}
        if not batched:
            desired, parts = desired[None], {key: value[None] for key, value in parts.items()}
        if self.n_features is not None and desired.shape[-1] != self.n_features:
            # Never let the mismatch reach the normaliser (a numpy broadcast error).
            raise ValueError(
                f"{self.name} was trained with {self.n_features // 4} points ({self.n_features} features); "
                f"the observation has {desired.shape[-1]} features ({desired.shape[-1] // 4} points)"
            )
        starts = None if episode_start is None else episode_starts(episode_start, len(desired))
        if self._previous_desired is None or self._previous_desired.shape != desired.shape:
            self._previous_desired = desired.copy()
        if starts is not None:
            starts = np.broadcast_to(starts, len(desired))
            self._previous_desired[starts] = desired[starts]
        flat = servoing_observation(
            parts["features"], desired, self._previous_desired, parts["joints"], **self.observation_options
        )
        self._previous_desired = desired.copy()
        return flat

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """The normalised joint step for raw observations; see :meth:`agents.base.Agent.predict`.

        ``deterministic=True`` (default) takes the policy's mean action.
        """
        batched = np.ndim(observation["desired"]) == 2
        actions, _ = self.model.predict(self.flat_observation(observation, episode_start), deterministic=deterministic)
        actions = np.asarray(actions, dtype=np.float32)
        return (actions if batched else actions[0]), state
