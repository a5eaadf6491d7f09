"""The exported model: encoder + decoder step + tokenizer decode, and the sampling loop.

`load_exported(dir)` checks an ONNX export (`read_spec`) and wraps its graphs in onnxruntime
sessions; `ExportedModel` runs them: `encode`, `decode_step` (one step with an explicit KV
cache), `sample` (the autoregressive loop), `predict` (sample + decode to waypoints),
`joint_futures` (K aggregated modes, world frame). `plan_fn_for` adapts a model to the
closed-loop planner interface.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from motionlm.features import FeatureConfig, from_frame, make_window, stack_windows
from motionlm.runtime.decoders import KDisksDecoder, VerletDecoder, token_decoder_for
from motionlm.runtime.feeds import check_feeds
from motionlm.runtime.sampling import as_generator, sample_tokens
from motionlm.runtime.sessions import GraphFn, onnx_graph_fn
from motionlm.runtime.spec import (
    SPEC_FILE,
    DecodingSpec,
    ExportError,
    ExportSpec,
    InputSpecError,
    cache_names,
    new_cache_names,
    read_spec,
)
from motionlm.scene import Scene

if TYPE_CHECKING:
    from motionlm.aggregate import Modes

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StepOutput:
    """One decoder step's results."""

    logits: np.ndarray  # (B, A, V) float32
    k: tuple[np.ndarray, ...]  # per layer (B, H, S + A, dh): the grown self-attention cache
    v: tuple[np.ndarray, ...]


@dataclass(frozen=True)
class Prediction:
    """R joint rollouts of the A modeled agents per scene, in the window frame (numpy);
    unpacks as (tokens, xy, heading). Both samplers return it: `ExportedModel.predict` and
    the eager `motionlm.rollout.predict`."""

    tokens: np.ndarray  # (B, R, A, T) int64
    xy: np.ndarray  # (B, R, A, T, 2) float32
    heading: np.ndarray  # (B, R, A, T) float32
    agent_valid: np.ndarray  # (B, A) bool: modeled agent present at t0 (slot padding False)

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter((self.tokens, self.xy, self.heading))


class ExportedModel:
    """An exported motionlm model: encoder + decoder step + tokenizer decode behind GraphFns.

    Build it with `load_exported(dir)` (onnxruntime) or `motionlm.export.load_pt2(dir)`
    (torch.export programs, same loop).
    """

    def __init__(
        self,
        spec: ExportSpec,
        graphs: Mapping[str, GraphFn],
        token_decoder: VerletDecoder | KDisksDecoder,
        path: Path | None = None,
    ):
        self.spec = spec
        self.path = path
        self._graphs = dict(graphs)
        self.token_decoder = token_decoder
        if token_decoder.vocab_size != spec.decoding.vocab_size:
            raise ExportError(
                f"tokenizer has {token_decoder.vocab_size} tokens but the decoder's "
                f"vocab_size is {spec.decoding.vocab_size}"
            )
        enc, dec = spec.graphs["encoder"], spec.graphs["decoder_step"]
        enc_out = {t.name for t in enc.outputs}
        n = spec.decoding.num_layers
        self._k_in, self._v_in = cache_names(n)[:n], cache_names(n)[n:]
        self._k_out, self._v_out = new_cache_names(n)[:n], new_cache_names(n)[n:]
        dec_in = [t.name for t in dec.inputs]
        for names, where, have in (
            (cache_names(n), "inputs", dec_in),
            (new_cache_names(n), "outputs", [t.name for t in dec.outputs]),
        ):
            missing = [m for m in names if m not in have]
            if missing:
                raise ExportError(
                    f"decoder_step {where} lack {missing} (decoding.num_layers = {n}); "
                    "re-export the model with this version of motionlm"
                )
        # Decoder-step inputs the runtime makes itself; every other one is an encoder output.
        made_here = {"step_tokens", "step", *cache_names(n)}
        self._scene_inputs = [m for m in dec_in if m not in made_here]
        lacking = sorted(set(self._scene_inputs) - enc_out)
        if lacking:
            raise ExportError(f"decoder_step inputs {lacking} are not encoder outputs")
        # Batch axis of each scene tensor: the step takes them per scene (format_version 3).
        self._batch_axis = {}
        for name in self._scene_inputs:
            shape = enc.output(name).shape
            if "B" not in shape:
                raise ExportError(f"encoder output {name!r} has no batch axis 'B': {shape}")
            self._batch_axis[name] = shape.index("B")
        if dec.inputs[dec_in.index("step_tokens")].shape[:2] != ("B", "R"):
            raise ExportError(
                "decoder_step input 'step_tokens' is not (B, R, A) (rollouts per scene); "
                "re-export the model with this version of motionlm"
            )

    # ---- properties

    @property
    def feature_config(self) -> FeatureConfig:
        return self.spec.feature_config

    @property
    def decoding(self) -> DecodingSpec:
        return self.spec.decoding

    def __repr__(self) -> str:
        d = self.decoding
        return (
            f"ExportedModel(backend={self.spec.backend!r}, V={d.vocab_size}, A={d.num_modeled}, "
            f"T={d.future_tokens}, layers={d.num_layers}, "
            + (f"quantization={self.spec.quantization!r}, " if self.spec.quantization else "")
            + f"path={str(self.path)!r})"
        )

    # ---- graph calls (checked against the spec)

    def run_graph(self, name: str, feeds: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """Run one graph after checking its inputs against export.json."""
        g = self.spec.graphs[name]
        return self._graphs[name](check_feeds(g, feeds))

    def encode(self, batch: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """stack_windows dict -> encoder outputs (memory, memory_valid, agent_emb, ...)."""
        return self.run_graph("encoder", batch)

    def decode_step(
        self,
        step_tokens: np.ndarray,
        step: int,
        scene: Mapping[str, np.ndarray],
        k_cache: Sequence[np.ndarray],
        v_cache: Sequence[np.ndarray],
        check: bool = True,
    ) -> StepOutput:
        """One decoder step for B scenes x R rollouts (BR rows, scene-major: scene b's
        rollouts are rows b*R .. b*R+R-1).

        step_tokens (BR, A); `scene`: encoder outputs (per scene, B); k_cache / v_cache: one
        (BR, H, S, dh) array per layer (a stacked (layers, BR, H, S, dh) array works too: its
        rows are per-layer views). -> StepOutput: logits (BR, A, V), k / v grown to
        (BR, H, S + A, dh) per layer. The graph takes (B, R, ...) views of the inputs and
        returns rows.

        `check=False` skips the export.json input check: only for feeds this runtime made
        itself from checked ones (the sampling loop's later steps; ~5% of a replan)."""
        n = self.decoding.num_layers
        if len(k_cache) != n or len(v_cache) != n:
            raise InputSpecError(
                f"decode_step: k_cache / v_cache need {n} layers, got {len(k_cache)} / "
                f"{len(v_cache)}"
            )
        first = self._scene_inputs[0]
        scenes = np.shape(scene[first])[self._batch_axis[first]]
        step_tokens = np.asarray(step_tokens)
        rows = step_tokens.shape[0] if step_tokens.ndim else 0
        if step_tokens.ndim != 2 or scenes == 0 or rows % scenes:
            raise InputSpecError(
                f"decode_step: step_tokens has shape {step_tokens.shape}; expected (B * R, A) "
                f"rows, R rollouts of each of the {scenes} scenes of {first!r}"
            )
        R = rows // scenes

        def split(x: np.ndarray) -> np.ndarray:  # (B * R, ...) -> (B, R, ...), a view
            x = np.asarray(x)
            if x.ndim == 0 or x.shape[0] != rows:
                return x  # the spec check names it
            return x.reshape(scenes, R, *x.shape[1:])

        feeds = {
            "step_tokens": split(step_tokens),
            "step": np.asarray(step, np.int64),
            **{m: split(x) for m, x in zip(self._k_in, k_cache)},
            **{m: split(x) for m, x in zip(self._v_in, v_cache)},
            **{m: scene[m] for m in self._scene_inputs},
        }
        if check:
            out = self.run_graph("decoder_step", feeds)
        else:
            out = self._graphs["decoder_step"](feeds)

        return StepOutput(  # the graph's outputs are rows already
            logits=out["logits"],
            k=tuple(out[m] for m in self._k_out),
            v=tuple(out[m] for m in self._v_out),
        )

    def decode_tokens(
        self,
        tokens: np.ndarray,
        start_xy: np.ndarray,
        start_heading: np.ndarray,
        prev_xy: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Tokens (..., T) + start state (..., 2) / (...) -> xy (..., T, 2), heading (..., T)."""
        tokens = np.asarray(tokens)
        if tokens.dtype.kind not in "iu":
            raise InputSpecError(f"decode_tokens: tokens must be integers, got {tokens.dtype}")
        V = self.token_decoder.vocab_size
        if tokens.size and (tokens.min() < 0 or tokens.max() >= V):
            raise InputSpecError(
                f"decode_tokens: token ids must be in 0..{V - 1}, got {tokens.min()}..{tokens.max()}"
            )
        lead = tokens.shape[:-1]
        for name, arr, tail in (
            ("start_xy", start_xy, (2,)),
            ("start_heading", start_heading, ()),
            ("prev_xy", prev_xy, (2,)),
        ):
            if np.shape(arr) != (*lead, *tail):
                raise InputSpecError(
                    f"decode_tokens: {name} has shape {np.shape(arr)}, expected {(*lead, *tail)}"
                )
        return self.token_decoder.decode(tokens.astype(np.int64), start_xy, start_heading, prev_xy)

    # ---- sampling

    def sample(
        self,
        batch: Mapping[str, np.ndarray],
        num_rollouts: int = 1,
        seed: int | np.random.Generator | Sequence[np.random.Generator] | None = None,
        temperature: float = 1.0,
        top_k: int = 0,
        top_p: float = 1.0,
        greedy: bool = False,
        num_steps: int | None = None,
    ) -> np.ndarray:
        """Joint autoregressive sampling: tokens (B, R, A, T) int64.

        The scene is encoded once and repeated R times (scene b's rollouts are rows
        b*R .. b*R+R-1); then T decoder steps with the KV cache, all A agents of a step sampled
        at once. `num_steps` < T samples only the first steps (shorter plans).

        `seed`: one seed / Generator for the batch, or a list of B np.random.Generators, one
        per scene: scene b's tokens are then drawn from its own generator exactly as a
        batch-of-one call with it draws them (closed-loop episodes batched at the plan call).
        """
        if num_rollouts < 1:
            raise ValueError(f"num_rollouts must be >= 1, got {num_rollouts}")
        rng = list(seed) if isinstance(seed, (list, tuple)) else as_generator(seed)
        d = self.decoding
        T = d.future_tokens if num_steps is None else int(num_steps)
        if not 1 <= T <= d.future_tokens:
            raise ValueError(f"num_steps must be in [1, {d.future_tokens}], got {num_steps}")
        enc = self.encode(batch)
        first = self._scene_inputs[0]
        B = enc[first].shape[self._batch_axis[first]]
        R, A = num_rollouts, d.num_modeled
        if isinstance(rng, list) and len(rng) != B:
            raise ValueError(f"sample: {len(rng)} generators for a batch of {B} scenes")
        # Step 0 is the same for every rollout (BOS tokens, empty cache): run it once per scene
        # and repeat its logits and cache R times (1/T of the decoder's work saved).
        empty = [np.zeros((B, d.num_heads, 0, d.head_dim), np.float32)] * d.num_layers
        prev = np.full((B, A), d.bos_token, np.int64)
        res = self.decode_step(prev, 0, enc, empty, empty)
        out = np.empty((B * R, A, T), np.int64)  # scene-major: scene b's rollouts b*R ..
        # Step 0's logits are filtered once per scene and drawn R times.
        prev = _sample_rows(res.logits, rng, temperature, top_k, top_p, greedy, repeats=R)
        out[:, :, 0] = prev
        if T == 1:
            return out.reshape(B, R, A, T)
        k_cache = [np.repeat(k, R, axis=0) for k in res.k]  # per layer (BR, H, A, dh)
        v_cache = [np.repeat(v, R, axis=0) for v in res.v]
        # Step 1 goes through decode_step's checks; later steps reuse the feeds, replacing
        # the tokens, the step and the caches (the graph's row outputs, viewed (B, R, ...)).
        res = self.decode_step(prev, 1, enc, k_cache, v_cache)
        logits = res.logits
        kv = [x.reshape(B, R, *x.shape[1:]) for x in (*res.k, *res.v)]
        feeds = {m: enc[m] for m in self._scene_inputs}
        run = self._graphs["decoder_step"]
        for t in range(1, T):
            if t > 1:
                feeds["step_tokens"] = prev.reshape(B, R, A)
                feeds["step"] = np.asarray(t, np.int64)
                feeds.update(zip((*self._k_in, *self._v_in), kv))
                o = run(feeds)
                logits = o["logits"]  # (B * R, A, V)
                kv = [o[m].reshape(B, R, *o[m].shape[1:]) for m in (*self._k_out, *self._v_out)]
            prev = _sample_rows(logits, rng, temperature, top_k, top_p, greedy)
            out[:, :, t] = prev
        return out.reshape(B, R, A, T)

    def predict(
        self,
        batch: Mapping[str, np.ndarray],
        num_rollouts: int = 1,
        seed: int | np.random.Generator | Sequence[np.random.Generator] | None = None,
        temperature: float = 1.0,
        top_k: int = 0,
        top_p: float = 1.0,
        greedy: bool = False,
        num_steps: int | None = None,
    ) -> Prediction:
        """Sample and decode: tokens (B, R, A, T), xy (B, R, A, T, 2), heading (window frame),
        agent_valid (B, A) = batch start_valid of the modeled agents."""
        tokens = self.sample(
            batch, num_rollouts, seed, temperature, top_k, top_p, greedy, num_steps
        )
        A = self.decoding.num_modeled
        B, R = tokens.shape[:2]

        def start(name: str) -> np.ndarray:
            if name not in batch:
                raise InputSpecError(f"predict: batch has no {name!r} (a stack_windows dict)")
            a = np.asarray(batch[name], np.float32)[:, :A]  # (B, A, ...)
            return np.broadcast_to(a[:, None], (B, R, *a.shape[1:]))

        xy, heading = self.decode_tokens(
            tokens, start("start_xy"), start("start_heading"), start("prev_xy")
        )
        if "start_valid" not in batch:
            raise InputSpecError("predict: batch has no 'start_valid' (a stack_windows dict)")
        agent_valid = np.asarray(batch["start_valid"], np.bool_)[:, :A]
        return Prediction(
            tokens=tokens, xy=xy.astype(np.float32), heading=heading, agent_valid=agent_valid
        )

    def joint_futures(
        self,
        scene: Scene,
        t0: int,
        centre: int,
        num_rollouts: int = 32,
        num_modes: int = 6,
        seed: int | np.random.Generator | None = None,
        temperature: float = 1.0,
        top_k: int = 0,
        top_p: float = 1.0,
        greedy: bool = False,
        **aggregate_kwargs: Any,
    ) -> Modes:
        """K joint futures of the A modeled agents around `centre` at step t0, world frame.

        Returns `motionlm.aggregate.Modes` with xy (K, A, T, 2) in the scene's world frame,
        prob (K,) (share of rollouts) and assignment (R,).
        """
        from motionlm.aggregate import aggregate_modes  # numpy only; imported when used

        w = make_window(scene, t0, centre, self.feature_config)
        batch = stack_windows([w])
        pred = self.predict(batch, num_rollouts, seed, temperature, top_k, top_p, greedy)
        A = self.decoding.num_modeled
        modes = aggregate_modes(
            pred.xy[0], w.start_valid[:A], num_modes=num_modes, **aggregate_kwargs
        )
        world = from_frame(modes.xy.astype(np.float64), w.origin).astype(np.float32)
        return _replace_xy(modes, world)


def _sample_rows(
    logits: np.ndarray,
    rng: np.random.Generator | list[np.random.Generator],
    temperature: float,
    top_k: int,
    top_p: float,
    greedy: bool,
    repeats: int = 1,
) -> np.ndarray:
    """`sample_tokens` with one generator, or per scene with one generator per scene: the
    rows (scene-major) split into len(rng) equal blocks, block g drawn from rng[g] alone."""
    if not isinstance(rng, list):
        return sample_tokens(logits, rng, temperature, top_k, top_p, greedy, repeats=repeats)
    n = len(logits) // len(rng)
    return np.concatenate(
        [
            sample_tokens(
                logits[g * n : (g + 1) * n], r, temperature, top_k, top_p, greedy, repeats
            )
            for g, r in enumerate(rng)
        ]
    )


def _replace_xy(modes: Modes, xy: np.ndarray) -> Modes:
    import dataclasses

    if dataclasses.is_dataclass(modes):
        return dataclasses.replace(modes, xy=xy)
    return modes._replace(xy=xy)  # type: ignore[attr-defined]  # a NamedTuple Modes


def load_exported(export_dir: str | Path, threads: int = 1, verify: bool = True) -> ExportedModel:
    """Load an ONNX export directory for onnxruntime (checks version, files and sha256)."""
    d = Path(export_dir)
    spec = read_spec(d, verify=verify)
    if spec.backend != "onnx":
        raise ExportError(
            f"{d / SPEC_FILE}: backend is {spec.backend!r}; load_exported runs 'onnx' exports "
            "(load torch.export 'pt2' exports with motionlm.export.load_pt2)"
        )
    graphs = {n: onnx_graph_fn(d / g.file, g, threads) for n, g in spec.graphs.items()}
    log.info("loaded export %s (motionlm %s)", d, spec.motionlm_version)
    return ExportedModel(spec, graphs, token_decoder_for(spec, d), d)


def plan_fn_for(
    model: ExportedModel,
    num_rollouts: int = 16,
    seed: int | np.random.Generator | None = 0,
    temperature: float = 1.0,
    top_k: int = 0,
    top_p: float = 1.0,
    greedy: bool = False,
    num_steps: int | None = None,
) -> Callable[[Mapping[str, np.ndarray]], tuple[np.ndarray, np.ndarray]]:
    """`plan_fn(batch) -> (xy (R, A, T, 2), tokens (R, A, T))` for the closed-loop policy.

    `batch` is a one-window stack_windows dict (B = 1); futures are in the window frame. One
    numpy Generator is drawn from for every call, so an episode's replans are reproducible
    from `seed`. `num_steps` (the policy's plan_tokens) samples shorter plans.
    """
    rng = as_generator(seed)

    def plan_fn(batch: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        pred = model.predict(batch, num_rollouts, rng, temperature, top_k, top_p, greedy, num_steps)
        return pred.xy[0], pred.tokens[0]

    return plan_fn
