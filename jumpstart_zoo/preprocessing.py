"""Observation recipes: the one piece of code that turns raw env observations into policy input.

Training builds its dataset with :meth:`Recipe.episode` (a whole recorded episode at once) and
the evaluation harness feeds live observations through :meth:`Recipe.online` — both call the
same per-observation function, so the policy sees bit-for-bit the same input at evaluation as
in training (the JumpStart study's own harness grayscaled Atari frames differently at
evaluation than in training; here that cannot happen). A recipe's id and parameters are stored
in the policy's ``config.json`` (``preprocessing``) and rebuilt from there.

Recipes:

- ``identity``: Box observations as float32.
- ``flatten_dict``: Dict observations (AntMaze, PointMaze, Kitchen) concatenated in a fixed
  key order (nested dicts flattened with sorted sub-keys), as float32.
- ``atari``: RGB frames → grayscale (``cv2.COLOR_RGB2GRAY``) → ``size``×``size``
  (``cv2.INTER_AREA``) → the last ``stack`` frames stacked channel-first, uint8; at an episode
  start the first frame fills the stack. (The study resized before graying: see ``study``.)
- ``study``: the JumpStart study's own *training* preprocessing, per domain (params
  ``{"domain": ..., "keys": [...]}``; its code, ``ut/d3rl_data.py``): AntMaze dict observations
  as ``[observation, achieved_goal, desired_goal]``; PointMaze and Kitchen ``observation`` only
  (the goal is never given); Atari RGB frames resized to 84×84 (``cv2.INTER_AREA``) *then*
  ``cv2.COLOR_RGB2GRAY``, uint8 0–255, 4 stacked channel-first with the first frame repeated;
  Adroit/MuJoCo/Classic arrays as they are (float32). Imported study checkpoints carry it, so
  they are evaluated with the inputs they were trained on (the study's own evaluation grayscaled
  with gymnasium's 0.2125/0.7154/0.0721 weights instead).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from .errors import ArtifactError

__all__ = ["Recipe", "OnlineRecipe", "RECIPES", "recipe_from_config", "default_recipe", "Identity",
           "FlattenDict", "AtariFrames", "Study", "study_recipe", "STUDY_KEYS", "STUDY_DOMAINS"]


class Recipe(ABC):
    """A preprocessing recipe (see module docstring)."""

    id: ClassVar[str]

    @property
    @abstractmethod
    def params(self) -> dict[str, Any]:
        """JSON-able parameters that rebuild this recipe."""

    def to_config(self) -> dict[str, Any]:
        """The ``preprocessing`` document of config.json."""
        return {"recipe": self.id, "params": self.params}

    @abstractmethod
    def one(self, obs: Any) -> np.ndarray:
        """Transform one raw observation (before any stacking)."""

    def episode(self, observations: Any) -> np.ndarray:
        """``(T+1, *shape)`` policy inputs for a recorded episode's ``T+1`` raw observations."""
        n = _length(observations)
        return np.stack([self.one(_index(observations, t)) for t in range(n)])

    def online(self, n_envs: int) -> OnlineRecipe:
        """Stateful per-env transformer for live evaluation."""
        return OnlineRecipe(self, n_envs)

    def observation_shape(self, raw_obs: Any) -> tuple[int, ...]:
        """Shape of the policy input for one raw observation."""
        return tuple(self.episode(_batch_of_one(raw_obs)).shape[1:])


class OnlineRecipe:
    """Applies a recipe to live observations of ``n_envs`` envs (stateless recipes)."""

    def __init__(self, recipe: Recipe, n_envs: int):
        self.recipe = recipe
        self.n_envs = n_envs

    def reset(self, env_index: int, obs: Any) -> np.ndarray:
        """Input for the first observation of a new episode in env ``env_index``."""
        return self.recipe.one(obs)

    def step(self, env_index: int, obs: Any) -> np.ndarray:
        """Input for a subsequent observation in env ``env_index``."""
        return self.recipe.one(obs)


def _length(observations: Any) -> int:
    if isinstance(observations, Mapping):
        return _length(next(iter(observations.values())))
    return len(observations)


def _index(observations: Any, t: int) -> Any:
    if isinstance(observations, Mapping):
        return {k: _index(v, t) for k, v in observations.items()}
    return observations[t]


def _batch_of_one(obs: Any) -> Any:
    if isinstance(obs, Mapping):
        return {k: _batch_of_one(v) for k, v in obs.items()}
    return np.asarray(obs)[None]


class Identity(Recipe):
    """Box observations, cast to float32."""

    id = "identity"

    @property
    def params(self) -> dict[str, Any]:
        """No parameters."""
        return {}

    def one(self, obs: Any) -> np.ndarray:
        """``obs`` as float32."""
        return np.asarray(obs, dtype=np.float32)


class FlattenDict(Recipe):
    """Dict observations concatenated in ``keys`` order (nested dicts: sorted sub-keys)."""

    id = "flatten_dict"

    def __init__(self, keys: list[str]):
        if not keys:
            raise ArtifactError("preprocessing", "flatten_dict needs at least one key")
        self.keys = list(keys)

    @property
    def params(self) -> dict[str, Any]:
        """``{"keys": [...]}``."""
        return {"keys": self.keys}

    def _flat(self, value: Any) -> list[np.ndarray]:
        if isinstance(value, Mapping):
            return [a for k in sorted(value) for a in self._flat(value[k])]
        return [np.asarray(value, dtype=np.float32).reshape(-1)]

    def one(self, obs: Any) -> np.ndarray:
        """The keys' values, flattened and concatenated, float32."""
        if not isinstance(obs, Mapping):
            raise ArtifactError("preprocessing", f"flatten_dict expects a dict observation, got "
                                                 f"{type(obs).__name__}")
        missing = [k for k in self.keys if k not in obs]
        if missing:
            raise ArtifactError("preprocessing", f"observation lacks keys {missing}; it has "
                                                 f"{sorted(obs)}")
        return np.concatenate([a for k in self.keys for a in self._flat(obs[k])])


def _rgb_frame(obs: Any, recipe: str) -> np.ndarray:
    """One observation as an ``(H, W, 3)`` uint8 RGB frame, or ArtifactError naming its shape."""
    frame = np.asarray(obs, dtype=np.uint8)
    if frame.ndim != 3 or frame.shape[-1] != 3:
        raise ArtifactError("preprocessing", f"{recipe} recipe expects RGB frames (H, W, 3), got "
                                             f"{frame.shape}")
    return frame


class AtariFrames(Recipe):
    """Grayscale, then resize, then stack (channel-first uint8): this project's Atari recipe.

    The study resized first and grayed second (:class:`Study`); the two differ by rounding.
    """

    id = "atari"

    def __init__(self, size: int = 84, stack: int = 4):
        if size < 8 or stack < 1:
            raise ArtifactError("preprocessing", f"atari recipe needs size >= 8 and stack >= 1, "
                                                 f"got size={size}, stack={stack}")
        self.size = int(size)
        self.stack = int(stack)

    @property
    def params(self) -> dict[str, Any]:
        """``{"size", "stack"}``."""
        return {"size": self.size, "stack": self.stack}

    def one(self, obs: Any) -> np.ndarray:
        """One RGB frame ``(H, W, 3)`` uint8 → ``(size, size)`` uint8 grayscale."""
        import cv2

        gray = cv2.cvtColor(_rgb_frame(obs, "atari"), cv2.COLOR_RGB2GRAY)
        return cv2.resize(gray, (self.size, self.size), interpolation=cv2.INTER_AREA)

    def _stacked(self, frames: list[np.ndarray]) -> np.ndarray:
        return np.stack(frames[-self.stack:], axis=0)

    def episode(self, observations: Any) -> np.ndarray:
        """``(T+1, stack, size, size)``: frame ``t`` stacked with the ``stack-1`` before it."""
        frames = [self.one(observations[t]) for t in range(len(observations))]
        out = []
        window = deque([frames[0]] * self.stack, maxlen=self.stack)
        for t, f in enumerate(frames):
            if t:
                window.append(f)
            out.append(self._stacked(list(window)))
        return np.stack(out)

    def online(self, n_envs: int) -> OnlineRecipe:
        """Per-env frame stacks."""
        return _AtariOnline(self, n_envs)


class _AtariOnline(OnlineRecipe):
    def __init__(self, recipe: AtariFrames, n_envs: int):
        super().__init__(recipe, n_envs)
        self._windows: list[deque[np.ndarray]] = [deque(maxlen=recipe.stack) for _ in range(n_envs)]

    def reset(self, env_index: int, obs: Any) -> np.ndarray:
        recipe: AtariFrames = self.recipe  # type: ignore[assignment]
        f = recipe.one(obs)
        self._windows[env_index] = deque([f] * recipe.stack, maxlen=recipe.stack)
        return recipe._stacked(list(self._windows[env_index]))

    def step(self, env_index: int, obs: Any) -> np.ndarray:
        recipe: AtariFrames = self.recipe  # type: ignore[assignment]
        self._windows[env_index].append(recipe.one(obs))
        return recipe._stacked(list(self._windows[env_index]))


class _StudyAtariFrames(AtariFrames):
    """The study's training frames: resize the RGB frame (INTER_AREA), then RGB→gray.

    Stacking and the online per-env stacks are :class:`AtariFrames`'.
    """

    id = "study"

    def one(self, obs: Any) -> np.ndarray:
        """One RGB frame ``(H, W, 3)`` uint8 → ``(size, size)`` uint8 grayscale, resized first."""
        import cv2

        small = cv2.resize(_rgb_frame(obs, "study"), (self.size, self.size),
                           interpolation=cv2.INTER_AREA)
        return cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)


#: The study's dict-observation keys by domain (``ut/d3rl_data.py episode_list_to_array``):
#: ids containing "antmaze" get all three, every other dict dataset ``observation`` only.
STUDY_KEYS: dict[str, tuple[str, ...]] = {
    "AntMaze": ("observation", "achieved_goal", "desired_goal"),
    "PointMaze": ("observation",),
    "Kitchen": ("observation",),
}
#: Domains the ``study`` recipe knows (the catalog's), and the study's frame size and stack.
STUDY_DOMAINS = ("AntMaze", "PointMaze", "Kitchen", "Atari", "Adroit", "MuJoCo", "Classic")
STUDY_ATARI_SIZE, STUDY_ATARI_STACK = 84, 4


class Study(Recipe):
    """The study's training preprocessing for one domain (see the module docstring).

    Args:
        domain: a catalog domain (:data:`STUDY_DOMAINS`).
        keys: dict domains only: the study's key order for the domain (:data:`STUDY_KEYS`);
            given so config.json says what is fed; anything else is refused.

    Raises:
        ArtifactError: an unknown domain, or keys that are not the study's for it (named).
    """

    id = "study"

    def __init__(self, domain: str, keys: list[str] | None = None):
        if domain not in STUDY_DOMAINS:
            raise ArtifactError("preprocessing", f"study recipe: unknown domain {domain!r}; "
                                                 "valid: " + ", ".join(STUDY_DOMAINS))
        want = list(STUDY_KEYS.get(domain, ()))
        if keys is not None and list(keys) != want:
            raise ArtifactError("preprocessing", f"study recipe: keys {list(keys)!r} are not the "
                                                 f"study's for {domain} ({want or 'no dict keys'})")
        self.domain = domain
        self.keys = want
        self._inner: Recipe
        if domain == "Atari":
            self._inner = _StudyAtariFrames(STUDY_ATARI_SIZE, STUDY_ATARI_STACK)
        elif want:
            self._inner = FlattenDict(want)
        else:
            self._inner = Identity()

    @property
    def params(self) -> dict[str, Any]:
        """``{"domain"}``, plus ``"keys"`` for dict domains."""
        return {"domain": self.domain, **({"keys": self.keys} if self.keys else {})}

    def one(self, obs: Any) -> np.ndarray:
        """One raw observation: ``(D,)`` float32 (dict/Box) or ``(84, 84)`` uint8 (Atari)."""
        return self._inner.one(obs)

    def episode(self, observations: Any) -> np.ndarray:
        """``(T+1, D)`` float32, or ``(T+1, 4, 84, 84)`` uint8 for Atari."""
        return self._inner.episode(observations)

    def online(self, n_envs: int) -> OnlineRecipe:
        """Per-env transformer (frame stacks for Atari)."""
        return self._inner.online(n_envs)


def study_recipe(domain: str) -> Study:
    """The ``study`` recipe of a catalog domain (``catalog.get(name).domain``)."""
    return Study(domain)


RECIPES: dict[str, type[Recipe]] = {r.id: r for r in (Identity, FlattenDict, AtariFrames, Study)}


def recipe_from_config(doc: Mapping[str, Any]) -> Recipe:
    """Rebuild a recipe from config.json's ``preprocessing`` document.

    Raises:
        ArtifactError: unknown recipe id or bad parameters (names the valid recipes).
    """
    rid = doc.get("recipe")
    if rid not in RECIPES:
        raise ArtifactError("config.json", f"unknown preprocessing recipe {rid!r}; valid: "
                                           + ", ".join(sorted(RECIPES)))
    try:
        return RECIPES[rid](**dict(doc.get("params") or {}))
    except TypeError as exc:
        raise ArtifactError("config.json", f"bad parameters for recipe '{rid}': {exc}") from None


def default_recipe(domain: str, observation_space: Any) -> Recipe:
    """The recipe this project trains a domain's data with.

    Atari: ``atari`` (84, 4). Dict observations: ``flatten_dict`` over ``observation`` then the
    goal keys (``desired_goal``, then ``achieved_goal`` if present). Box: ``identity``. This is
    not exactly the study's (it grayed after resizing, ordered AntMaze's goals the other way and
    gave PointMaze/Kitchen policies ``observation`` only): :func:`study_recipe` is.
    """
    import gymnasium as gym

    if domain == "Atari":
        return AtariFrames()
    if isinstance(observation_space, gym.spaces.Dict):
        keys = [k for k in ("observation", "desired_goal", "achieved_goal")
                if k in observation_space.spaces]
        keys += sorted(k for k in observation_space.spaces if k not in keys)
        return FlattenDict(keys)
    return Identity()
