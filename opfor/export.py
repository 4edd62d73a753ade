"""The acting policy of a run as ONNX, the format game engines load (Unity Sentis, Unreal NNE, onnxruntime).

The graph is the whole decision, history included, so an engine needs no opfor code but the
window rule:

- input ``window``: float32 ``(batch, frames, obs_dim)``, the last ``frames`` observations of
  the episode, oldest first, the current one last; slots before the episode's first observation
  are zeros (:mod:`opfor.policies.history`). The engine keeps this buffer: zero it at an episode's
  start, then each decision shift it up one row and write the new observation into the last.
- outputs ``action`` int64 ``(batch,)`` (the most probable action, index into the arena's
  actions), ``probs`` float32 ``(batch, actions)`` and ``value`` float32 ``(batch,)``.

The file's metadata (``opfor.*`` keys) records frames, obs_dim, the action names and the rule.

An ``mlp-fs`` policy with a frame encoder (``frame_features``; mlp-fs's default) also gets
``NAME.step.onnx``: inputs ``observation`` ``(batch, obs_dim)`` and ``past`` ``(batch, frames - 1,
frame_features)``, the codes
of the window's older frames (oldest first; before the episode's first observation, the code of
a zero observation); outputs ``action``, ``probs``, ``value`` and ``code``, the new frame's code
(its ``opfor.frame_code`` key gives the width). Each frame is encoded once, when it arrives.

A ``gpt2`` policy also gets ``NAME.step.onnx`` beside ``NAME.onnx`` (named by the ``opfor.step``
key): the same decision from the new observation and the agent's KV cache instead of its window
(:class:`SteppingPolicy`), which :mod:`opfor.runtime` uses so that a frame costs one new position
per layer rather than a window's. Inputs ``observation`` ``(batch, obs_dim)`` and, per layer
``i``, ``past_key_i``/``past_value_i`` float32 ``(batch, span_i, heads, head_dim)`` and
``past_mask_i`` bool ``(batch, span_i)``; outputs ``action``, ``probs``, ``value`` as above and
``present_key_i``/``present_value_i``/``present_mask_i``, the cache moved on by this step. An
episode starts from zeros and an all-false mask; the spans are in its ``opfor.cache`` key.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from opfor.arena import ACTIONS
from opfor.errors import OpforError
from opfor.policies import OpforPolicy, Run, load_run
from opfor.policies.run import WINDOW_DOC
from opfor.threads import onnx_session

OPSET = 18


class ActingPolicy(nn.Module):
    """What a game runs each decision: window in; action, probabilities and value out."""

    def __init__(self, policy: OpforPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, window: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Greedy action, action probabilities and value of each window."""
        logits, value = self.policy.logits_and_values(window)
        probs = torch.softmax(logits, dim=-1)
        return probs.argmax(dim=-1), probs, value


def _decision(policy: OpforPolicy, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    latent_pi, latent_vf = policy.mlp_extractor(features)
    probs = torch.softmax(policy.action_net(latent_pi), dim=-1)
    return probs.argmax(dim=-1), probs, policy.value_net(latent_vf).squeeze(-1)


class FrameCodePolicy(nn.Module):
    """An ``mlp-fs`` policy with a frame encoder (``frame_features``), one frame at a time: the new
    observation and the codes of the window's ``frames - 1`` older frames in; the decision and the
    new frame's code (for the runtime to keep) out."""

    def __init__(self, policy: OpforPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, observation: torch.Tensor, past: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Greedy action, probabilities, value, and the code of ``observation``."""
        base = self.policy.features_extractor
        code = base.encoder(observation)
        features = base.net(torch.cat([past, code[:, None]], dim=1))
        return (*_decision(self.policy, features), code)


class SteppingPolicy(nn.Module):
    """A ``gpt2`` policy's decision from the new observation and its KV cache (``forward_step``)."""

    def __init__(self, policy: OpforPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, observation: torch.Tensor, *cache: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Greedy action, probabilities, value, and each layer's key, value and mask moved on by one step."""
        layers = [tuple(cache[i : i + 3]) for i in range(0, len(cache), 3)]
        features, moved = self.policy.features_extractor.forward_step(observation, layers)
        return (*_decision(self.policy, features), *(t for layer in moved for t in layer))


def cache_layout(policy: OpforPolicy) -> list[dict[str, int]]:
    """Span, heads and head size of each layer's KV cache of a ``gpt2`` policy."""
    base = policy.features_extractor
    return [
        {"span": span, "heads": block.attn.num_heads, "head_dim": block.attn.head_dim}
        for span, block in zip(base.spans, base.blocks, strict=True)
    ]


def _export_step(run: Run, path: Path, meta: dict[str, str]) -> None:
    import onnx

    layout = cache_layout(run.policy)
    obs_dim = run.policy.observation_space.shape[1]
    example: list[torch.Tensor] = [torch.zeros(2, obs_dim)]
    inputs, outputs = ["observation"], ["action", "probs", "value"]
    for i, c in enumerate(layout):
        kv = torch.zeros(2, c["span"], c["heads"], c["head_dim"])
        example += [kv, kv.clone(), torch.zeros(2, c["span"], dtype=torch.bool)]
        inputs += [f"past_key_{i}", f"past_value_{i}", f"past_mask_{i}"]
        outputs += [f"present_key_{i}", f"present_value_{i}", f"present_mask_{i}"]
    batch = torch.export.Dim("batch")
    tmp = path.with_name(path.name + ".tmp")
    with torch.no_grad(), _quiet_exporter():
        program = torch.onnx.export(
            SteppingPolicy(run.policy).eval(),
            tuple(example),
            input_names=inputs,
            output_names=outputs,
            dynamic_shapes=({0: batch}, tuple({0: batch} for _ in example[1:])),
            opset_version=OPSET,
            dynamo=True,
            verbose=False,
        )
    program.save(str(tmp))
    model = onnx.load(str(tmp))
    for key, value in {**meta, "opfor.cache": json.dumps(layout)}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    onnx.save(model, str(tmp))
    os.replace(tmp, path)


def export_onnx(run: Run | str | Path, path: str | Path, shield=None) -> Path:
    """Write the run's acting policy to ``path`` as ONNX (see the module docstring for its interface).

    ``shield`` (a :class:`~opfor.refinement.shield_graph.ShieldedActingPolicy`'s behavior and
    rules, as ``(behavior, rules)``) puts the shield into the graph: docs/refinement.md, "Shield".
    """
    if not isinstance(run, Run):
        run = load_run(run)
    path = Path(path)
    if path.is_dir():
        raise OpforError(f"{path}: is a directory; give the .onnx file to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    frames, obs_dim = run.policy.observation_space.shape
    meta = {
        "opfor.frames": str(frames),
        "opfor.obs_dim": str(obs_dim),
        "opfor.actions": json.dumps(list(ACTIONS)),
        "opfor.window": WINDOW_DOC,
        "opfor.policy": json.dumps(run.policy_config.to_dict()),
        "opfor.void_repeated_reload": json.dumps(run.void_repeated_reload),
    }
    batch = torch.export.Dim("batch")
    if shield is None:
        module = ActingPolicy(run.policy).eval()
        inputs = {"window": torch.zeros(2, frames, obs_dim)}
        outputs = ["action", "probs", "value"]
        base = run.policy.features_extractor
        step = path.with_name(f"{path.stem}.step.onnx")
        if hasattr(base, "forward_step"):
            _export_step(run, step, meta)
            meta["opfor.step"] = step.name
        elif getattr(base, "encoder", None) is not None and frames > 1:
            width = base.encoder[0].out_features
            step_inputs = {"observation": torch.zeros(2, obs_dim), "past": torch.zeros(2, frames - 1, width)}
            step_meta = {**meta, "opfor.frame_code": json.dumps({"features": width})}
            outs = ["action", "probs", "value", "code"]
            _write(FrameCodePolicy(run.policy).eval(), step_inputs, outs, batch, step_meta, step)
            meta["opfor.step"] = step.name
    else:
        from opfor.refinement.shield_graph import ShieldedActingPolicy

        behavior, rules = shield
        module = ShieldedActingPolicy(
            run.policy, behavior, rules, run.arena, void_repeated_reload=run.void_repeated_reload
        ).eval()
        inputs = {"window": torch.zeros(2, frames, obs_dim), **module.initial_state(2)}
        outputs = [*SHIELD_OUTPUTS]
        meta |= shield_metadata(module, behavior, rules)
    return _write(module, inputs, outputs, batch, meta, path)


# Outputs of a shielded export; the next_* ones are fed back as the inputs of the same name.
SHIELD_OUTPUTS = (
    "action",
    "probs",
    "value",
    "policy_action",
    "overridden",
    "next_behavior_state",
    "next_time_in_state",
    "next_pending",
    "next_history",
)


def shield_metadata(module, behavior, rules) -> dict[str, str]:
    """What an engine needs to carry the shield's state: initial values and the history's columns."""
    initial = {k: v[0].tolist() for k, v in module.initial_state(1).items()}
    return {
        "opfor.shield.rules": json.dumps([r.name for r in rules]),
        "opfor.shield.behavior": json.dumps({"name": behavior.name, "sha256": behavior.sha256}),
        "opfor.shield.states": json.dumps(list(behavior.labels)),
        "opfor.shield.initial": json.dumps(initial),
        "opfor.shield.history": json.dumps(
            ["in_episode", "action", "behavior_action", "behavior_state", *behavior.vocabulary.percepts]
        ),
        "opfor.shield.carry": "feed next_behavior_state, next_time_in_state, next_pending and next_history "
        "back as behavior_state, time_in_state, pending and history; at an episode's start use "
        "opfor.shield.initial",
    }


def _write(
    module: nn.Module, inputs: dict, outputs: list[str], batch, meta: dict[str, str], path: Path
) -> Path:
    import onnx

    tmp = path.with_name(path.name + ".tmp")
    # The dynamo exporter: the TorchScript one has no ONNX form of the ops transformers' causal mask uses.
    with torch.no_grad(), _quiet_exporter():
        program = torch.onnx.export(
            module,
            tuple(inputs.values()),
            input_names=list(inputs),
            output_names=outputs,
            dynamic_shapes=tuple({0: batch} for _ in inputs),
            opset_version=OPSET,
            dynamo=True,
            verbose=False,
        )
    program.save(str(tmp))
    model = onnx.load(str(tmp))
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    onnx.save(model, str(tmp))
    os.replace(tmp, path)
    return path


@contextlib.contextmanager
def _quiet_exporter():
    """Silence the exporter's progress lines and its warnings about optional torchvision ops."""
    loggers = [logging.getLogger(name) for name in ("torch.onnx", "torch._dynamo", "torch.export")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def onnx_actions(path: str | Path, windows: np.ndarray) -> np.ndarray:
    """Run an exported policy with onnxruntime on windows ``(B, frames, obs_dim)``; its actions."""
    session = onnx_session(str(path))
    return session.run(["action"], {"window": np.ascontiguousarray(windows, dtype=np.float32)})[0]


def check_export(run: Run, path: str | Path, steps: int, seed: int = 0) -> tuple[int, int]:
    """Decisions of a ``steps``-long rollout (torch acting) at which onnxruntime picks torch's action
    (from the window, and for ``gpt2`` also step by step from its KV cache, ``NAME.step.onnx``)."""
    from opfor.arena import KillBoxEnv, episode_seed
    from opfor.policies import HistoryWrapper
    from opfor.runtime import PolicyRuntime

    env = HistoryWrapper(KillBoxEnv(config=run.arena), run.frames)
    windows, actions, starts = [], [], []
    k = 0
    window, _ = env.reset(seed=episode_seed(seed, k))
    starts.append(0)
    with torch.inference_mode():
        while len(windows) < steps:
            logits, _ = run.policy.logits_and_values(torch.from_numpy(window)[None])
            action = int(logits.argmax(-1)[0])
            windows.append(window)
            actions.append(action)
            window, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                k += 1
                window, _ = env.reset(seed=episode_seed(seed, k))
                starts.append(len(windows))
    want = np.array(actions)
    agree = onnx_actions(path, np.stack(windows)) == want
    runtime = PolicyRuntime(path, max_agents=1)
    if runtime.cached:
        agent = runtime.add()
        for t, w in enumerate(windows):
            if t in starts:
                runtime.reset(agent)
            agree[t] &= runtime.act([agent], w[-1:])[0] == want[t]
    return int(agree.sum()), len(actions)


def check_shielded_export(run: Run, path: str | Path, behavior, rules, steps: int, seed: int = 0) -> dict:
    """A ``steps``-long rollout of the Python :class:`ShieldedAgent` (argmax) beside the exported graph.

    The graph is fed its own carried state each decision; returns how many decisions agreed and
    both sides' override counts.
    """
    import onnxruntime as ort

    from opfor.arena import KillBoxEnv, episode_seed
    from opfor.policies import PolicyAgent
    from opfor.refinement.shield_graph import ShieldedActingPolicy

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    initial = {
        k: v.numpy()
        for k, v in ShieldedActingPolicy(run.policy, behavior, rules, run.arena).initial_state(1).items()
    }
    from opfor.refinement.shield import ShieldedAgent

    agent = ShieldedAgent(PolicyAgent(run, deterministic=True), behavior, rules)
    env = KillBoxEnv(config=run.arena)
    read = env.percept_reader.read
    agree = total = onnx_overrides = 0
    k = 0
    while total < steps:
        obs, _ = env.reset(seed=episode_seed(seed, k))
        agent.reset()
        carried = dict(initial)
        window = np.zeros((1, *run.policy.observation_space.shape), np.float32)
        first = True
        while total < steps:
            window[0, :-1] = 0.0 if first else window[0, 1:]
            window[0, -1] = obs
            first = False
            out = dict(
                zip(
                    SHIELD_OUTPUTS,
                    session.run(list(SHIELD_OUTPUTS), {"window": window, **carried}),
                    strict=True,
                )
            )
            carried = {name: out[f"next_{name}"] for name in initial}
            action = agent.act(obs, read(obs))
            agree += int(out["action"][0]) == action
            onnx_overrides += int(out["overridden"][0])
            total += 1
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        k += 1
    return {
        "agree": agree,
        "total": total,
        "overrides": agent.stats.overrides,
        "onnx_overrides": onnx_overrides,
    }
