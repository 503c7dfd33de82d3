"""ONNX export of sb3_decil policies: :func:`export_onnx`, behind ``policy.export_onnx(path)``.

One function for every policy class, driven by two hooks of
:class:`~sb3_decil.policies.base.ImitationPolicy`: ``_export_layout`` (the recurrent state and
noise input the graph carries, a :class:`~sb3_decil.deploy.GraphLayout`) and ``_export_step``
(the traceable computation from raw observations to the networks' action output). The graph
adds the action un-normalization and the clip to the action space's bounds (or the argmax of
Discrete logits); its inputs, outputs and metadata are described in :mod:`sb3_decil.deploy`.

The graph is traced with torch's TorchScript-based exporter (``torch.onnx.export(...,
dynamo=False)``, ONNX opset :data:`OPSET`), which needs no onnxscript and traces the same
policy to the same bytes; the ``onnx`` package (the ``[export]`` extra) adds the metadata.
"""

from __future__ import annotations

import io
import os
import warnings
from typing import TYPE_CHECKING, Any, cast

import torch
from gymnasium import spaces
from torch import nn

from sb3_decil.deploy import ModelInfo
from sb3_decil.errors import ExportError, MethodOutputError, missing_extra, short_repr
from sb3_decil.files import as_path, atomic_write, read_head, starts_like_safetensors
from sb3_decil.version import __version__

if TYPE_CHECKING:
    from sb3_decil.policies.base import ImitationPolicy

OPSET = 17
"""The ONNX opset the graph is exported with."""
TRACE_BATCH = 2
"""Rows of the example inputs the graph is traced with (the batch axis stays dynamic)."""


class InferenceGraph(nn.Module):
    """What an export traces: ``forward(observation, [episode_start, *state], [noise])`` ->
    ``(actions, [logits], *next_state)`` (:mod:`sb3_decil.deploy`'s layout)."""

    def __init__(self, policy: ImitationPolicy) -> None:
        super().__init__()
        self.policy = policy
        self.layout = policy._export_layout()
        if not policy.discrete_actions:
            device = policy.obs_normalizer.mean.device
            for name in ("low", "high"):
                bound = getattr(policy.action_space, name)
                self.register_buffer(
                    name, torch.as_tensor(bound, dtype=torch.float32, device=device)
                )

    def forward(self, observation: torch.Tensor, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        n_state = len(self.layout.state)
        episode_start = inputs[0] if n_state else None
        state = tuple(inputs[1 : 1 + n_state])
        noise = inputs[-1] if self.layout.noise is not None else None
        output, next_state = self.policy._export_step(observation, state, episode_start, noise)
        self.policy.check_action_output(output, observation.shape[0])
        if self.policy.discrete_actions:
            actions = self.policy.actions_from_output(output, deterministic=True)
            return (actions, output, *next_state)
        actions = self.policy.action_normalizer.unnormalize(output)
        low, high = cast(torch.Tensor, self.low), cast(torch.Tensor, self.high)  # buffers
        return (torch.minimum(torch.maximum(actions, low), high), *next_state)

    def example_inputs(self) -> tuple[torch.Tensor, ...]:
        """Inputs of the right shapes and dtypes to trace with."""
        device = self.policy.obs_normalizer.mean.device
        n = TRACE_BATCH
        inputs = [torch.zeros(n, self.policy.obs_dim, device=device)]
        if self.layout.state:
            inputs.append(torch.ones(n, dtype=torch.bool, device=device))
            inputs += [torch.zeros(n, *a.shape, device=device) for a in self.layout.state]
        if self.layout.noise is not None:
            inputs.append(torch.zeros(n, len(self.layout.noise), device=device))
        return tuple(inputs)


def _onnx() -> Any:
    try:
        import onnx
    except ImportError as error:
        raise ImportError(missing_extra("onnx", "export", "onnx==1.23.1")) from error
    return onnx


def export_onnx(policy: ImitationPolicy, path: str | os.PathLike) -> None:
    """Write ``policy``'s deterministic inference graph and its metadata to ``path`` (one
    atomic write; a previous file stays intact on failure).
    :class:`~sb3_decil.errors.ExportError` when the policy's inference does not trace or
    ``path`` is named ``.safetensors`` or holds a checkpoint; ImportError naming the
    ``[export]`` extra without onnx."""
    path = as_path(path)
    if path.suffix.lower() == ".safetensors" or starts_like_safetensors(read_head(path)):
        raise ExportError(
            f"cannot export to {path}: it is named or holds a checkpoint, which an export never "
            "replaces (name the export .onnx); nothing was written"
        )
    onnx = _onnx()
    if not policy.is_fitted:
        policy._warn_untrained()
    graph = InferenceGraph(policy)
    layout = graph.layout
    inputs = layout.input_names()
    outputs = layout.output_names(policy.discrete_actions)
    buffer = io.BytesIO()
    was_training = policy.training
    policy.set_training_mode(False)
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # the exporter's deprecation notice, and tracer notes on shapes it records as
            # constants (each policy's agreement with its predict is tested at other batches)
            warnings.simplefilter("ignore")
            torch.onnx.export(
                graph,
                graph.example_inputs(),
                buffer,  # type: ignore[arg-type]  # torch.onnx.export writes file-likes too
                input_names=inputs,
                output_names=outputs,
                dynamic_axes={name: {0: "batch"} for name in inputs + outputs},
                opset_version=OPSET,
                dynamo=False,
            )
    except MethodOutputError:
        raise
    except Exception as error:  # what tracing raises depends on the op that failed
        raise ExportError(
            f"{type(policy).__name__} could not be exported to ONNX: "
            f"{type(error).__name__}: {short_repr(str(error), 300)}"
        ) from error
    finally:
        policy.set_training_mode(was_training)
    model = onnx.load_model_from_string(buffer.getvalue())
    settings = policy.hyperparameters.to_dict()
    info = ModelInfo(
        policy_class=policy.registry_name,
        inference=str(settings.get("inference", "")),
        version=__version__,
        hyperparameters=settings,
        observation_space=cast(spaces.Box, policy.observation_space),
        action_space=cast(spaces.Box | spaces.Discrete, policy.action_space),
        layout=layout,
        env_id=policy.env_id,
    )
    for key, value in info.to_metadata().items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    model.producer_name, model.producer_version = "sb3_decil", __version__
    onnx.checker.check_model(model)
    atomic_write(path, lambda handle: handle.write(model.SerializeToString()))
