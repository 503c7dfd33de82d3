"""Mutation check: break what defines each method, one source edit at a time, and run the tests
that should notice.

Each mutation is applied to a fresh copy of the package and tests in a temp folder; it is
*caught* when the tests named with it fail there. The copy without any mutation must pass the
same tests (else the row says so), so a caught mutation is the mutation's doing.

    python -m benchmarks.mutations [--only NAME ...] [--out benchmarks/results/mutations.md]
    make mutants
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from benchmarks.common import RESULTS

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutation:
    """Replace ``old`` (which must occur exactly once in ``path``) by ``new``; ``tests`` are
    pytest node ids expected to fail."""

    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]


MUTATIONS = (
    Mutation(
        "DeCIL.denoise() ignores next_observations and uses f(x)",
        "sb3_decil/policies/decil.py",
        "            y = self.obs_normalizer(torch.as_tensor(next_obs, device=self.device))",
        "            y = self.dynamics(x)[:, -self.obs_dim :]",
        ("tests/policies/test_decil.py::test_denoiser_beats_its_inputs_and_an_input_blind_denoiser_on_held_out_episodes",),
    ),
    Mutation(
        "DeCIL's denoiser trained with zero noise",
        "sb3_decil/policies/decil.py",
        "        noise = torch.randn(target.shape, generator=generator, device=device)",
        "        noise = torch.zeros(target.shape, device=device)",
        ("tests/policies/test_decil.py::test_denoiser_beats_its_inputs_and_an_input_blind_denoiser_on_held_out_episodes",),
    ),
    Mutation(
        "DeCIL's filter ignores the observation (pure prediction)",
        "sb3_decil/policies/decil.py",
        "        state = self.denoiser(torch.cat([estimate, corrupted], dim=-1))[:, self.act_dim :]",
        "        state = self.denoiser(torch.cat([estimate, self.dynamics(estimate)], dim=-1))[:, self.act_dim :]",
        ("tests/policies/test_decil_filter.py::test_filter_estimate_beats_the_raw_observation_on_a_linear_system",),
    ),
    Mutation(
        "DeCIL's filter never filters (estimate = observation)",
        "sb3_decil/policies/decil.py",
        "        return (self.filter_step(memory[0], obs),)",
        "        return (obs,)",
        ("tests/policies/test_decil_filter.py::test_filter_estimate_beats_the_raw_observation_on_a_linear_system",),
    ),
    Mutation(
        "DeCIL's adaptive filter always trusts d (gain 1: the plain filter)",
        "sb3_decil/policies/decil.py",
        "        gain = torch.clamp(noise_var / mismatch_var.clamp(min=1e-12), max=1.0)",
        "        gain = torch.ones_like(noise_var)",
        ("tests/policies/test_decil_filter.py::test_adaptive_filter_measures_the_noise_and_passes_clean_observations",),
    ),
    Mutation(
        "DeCIL's adaptive filter never trusts d (gain 0: the one-step policy)",
        "sb3_decil/policies/decil.py",
        "        gain = torch.clamp(noise_var / mismatch_var.clamp(min=1e-12), max=1.0)",
        "        gain = torch.zeros_like(noise_var)",
        ("tests/policies/test_decil_filter.py::test_adaptive_filter_measures_the_noise_and_passes_clean_observations",),
    ),
    Mutation(
        "DeCIL's adaptive noise estimate without the second difference's factor 6",
        "sb3_decil/policies/decil.py",
        "        noise_var = noise_var + rates[:, 1:] * (_bounded_square(curvature) / 6 - noise_var)",
        "        noise_var = noise_var + rates[:, 1:] * (_bounded_square(curvature) - noise_var)",
        ("tests/policies/test_decil_filter.py::test_adaptive_filter_measures_the_noise_and_passes_clean_observations",),
    ),
    Mutation(
        "training seed ignored (generator always seeded with 0)",
        "sb3_decil/training.py",
        "    return torch.Generator(device=device).manual_seed(seed)",
        "    return torch.Generator(device=device).manual_seed(0)",
        ("tests/policies/test_harness.py::test_training_seed_alone_changes_the_weights",),
    ),
    Mutation(
        "Intersection human beta default 20 -> 2",
        "sb3_decil/envs/intersection.py",
        "        horizon: int = 20,\n        beta: float = 20.0,",
        "        horizon: int = 20,\n        beta: float = 2.0,",
        ("tests/envs/test_intersection.py::test_env_humans_move_like_the_reference_demonstrator_of_the_paper",),
    ),
    Mutation(
        "DiffusionPolicy ignores the observation",
        "sb3_decil/policies/diffusion.py",
        "        return self.denoiser(torch.cat([noisy, obs, emb], dim=1))",
        "        return self.denoiser(torch.cat([noisy, torch.zeros_like(obs), emb], dim=1))",
        ("tests/policies/test_diffusion.py::test_modes_follow_the_observation",),
    ),
    Mutation(
        "StableBC penalty detached from the graph",
        "sb3_decil/policies/stable_bc.py",
        '        terms = {"eigen_penalty": positive_eigen_mass(jacobian[:, :, self._controlled]).mean()}',
        '        terms = {"eigen_penalty": positive_eigen_mass(jacobian[:, :, self._controlled]).mean().detach()}',
        ("tests/policies/test_stable_bc.py",),
    ),
    Mutation(
        "ObservationNoise returns the clean observation",
        "sb3_decil/wrappers.py",
        "        return self.perturb(obs), reward, terminated, truncated, info",
        "        return obs, reward, terminated, truncated, info",
        ("tests/test_wrappers.py",),
    ),
    Mutation(
        "load() skips the weights",
        "sb3_decil/policies/base.py",
        "    file.read_into(state, policy.entries_allowed_infinite())",
        "    pass",
        ("tests/test_checkpoint.py::test_normalizer_buffers_saved_with_policy", "tests/test_checkpoint.py::test_checkpoint_of_format_1_before_qualified_names_loads"),
    ),
    Mutation(
        "NoisyBC trains on clean observations",
        "sb3_decil/policies/noisy_bc.py",
        "        return obs + self.noise_std * noise",
        "        return obs + 0.0 * noise",
        ("tests/policies/test_noisy_bc.py",),
    ),
    Mutation(
        "BC's actor ignores the observation",
        "sb3_decil/policies/bc.py",
        "        loss = batch.action_loss(self.actor(batch.obs))",
        "        loss = batch.action_loss(self.actor(torch.zeros_like(batch.obs)))",
        ("tests/policies/test_harness.py::test_beats_a_goal_only_controller_on_the_same_episodes[BC]",),
    ),
    Mutation(
        "JointBC's loss weights swapped",
        "sb3_decil/data/batch.py",
        "        return action_weight * action + (1 - action_weight) * state, action, state",
        "        return (1 - action_weight) * action + action_weight * state, action, state",
        ("tests/policies/test_joint_bc.py",),
    ),
    Mutation(
        "DART labels with the executed (noisy) action",
        "sb3_decil/data/rollout.py",
        "        actions.append(action)",
        "        actions.append(sent)",
        ("tests/algorithms/test_dart.py",),
    ),
    Mutation(
        "MOReL never halts (infinite USAD threshold)",
        "sb3_decil/algorithms/morel.py",
        "        return float(self.threshold)",
        "        return float(\"inf\")",
        ("tests/algorithms/test_morel.py",),
    ),
    Mutation(
        "ObservationEMA ignores alpha (no smoothing)",
        "sb3_decil/smoothing.py",
        "            average = self.alpha * batch + (1 - self.alpha) * previous",
        "            average = batch",
        ("tests/test_smoothing.py",),
    ),
    Mutation(
        "eval CLI ignores --noise-on (noise on both sides)",
        "sb3_decil/cli.py",
        "    act_mode = args.noise_mode if noise_on != \"observations\" else None",
        "    act_mode = args.noise_mode",
        ("tests/test_cli.py::test_eval_runs_a_decil_checkpoint_in_another_mode_under_sensor_noise",),
    ),
    Mutation(
        "eval CLI ignores --inference",
        "sb3_decil/cli.py",
        "            policy.set_inference(mode)",
        "            pass",
        ("tests/test_cli.py::test_eval_runs_a_decil_checkpoint_in_another_mode_under_sensor_noise",),
    ),
    Mutation(
        "a loaded checkpoint forgets its env_id",
        "sb3_decil/policies/base.py",
        "    policy.env_id = env_id",
        "    policy.env_id = None",
        ("tests/test_checkpoint.py::test_env_id_is_saved_when_set_and_checked_on_load",),
    ),
    Mutation(
        "MOReL's PPO keeps SB3's default logger (a /tmp folder per run)",
        "sb3_decil/algorithms/morel.py",
        "            agent.set_logger(Logger(folder=None, output_formats=[]))",
        "            pass",
        ("tests/algorithms/test_morel.py::test_training_makes_no_sb3_log_folder",),
    ),
    Mutation(
        "a study cell reusing a training keeps the first cell's DeCIL mode",
        "benchmarks/robustness.py",
        "                policy.set_inference(variant.kwargs.get(\"inference\", \"one_step\"))",
        "                pass",
        ("tests/benchmarks/test_robustness.py::test_cells_with_the_same_training_share_its_weights",),
    ),
    Mutation(
        "held-out selection returns the first candidate, whatever its error",
        "sb3_decil/selection.py",
        "    best = min(errors, key=lambda name: errors[name] if np.isfinite(errors[name]) else np.inf)",
        "    best = next(iter(errors))",
        ("tests/test_selection.py::test_picks_the_trained_candidate_over_an_untrained_one",),
    ),
    Mutation(
        "held-out selection scores the candidates on their training episodes",
        "sb3_decil/selection.py",
        "        errors[name] = heldout_action_error(policy, held_out, scale)",
        "        errors[name] = heldout_action_error(policy, train, scale)",
        ("tests/test_selection.py::test_picks_the_trained_candidate_over_an_untrained_one",),
    ),
    Mutation(
        "no seed: every build starts from the same weights",
        "sb3_decil/policies/base.py",
        "                torch.seed()  # fresh entropy: the fork would give every build the same weights",
        "                pass",
        ("tests/policies/test_harness.py::test_no_seed_draws_fresh_weights_and_leaves_the_global_generator",),
    ),
    Mutation(
        "DeCIL's noise range ignored (every row at noise_std)",
        "sb3_decil/policies/decil.py",
        "        return (self.noise_std_max / self.noise_std) ** u",
        "        return torch.ones(n, 1, device=device)",
        ("tests/policies/test_decil.py::test_a_noise_range_draws_log_uniform_scales",),
    ),
    Mutation(
        "DeCIL's next-state residual takes the joint input's first dims",
        "sb3_decil/policies/decil.py",
        "        return corrupted[..., -self.obs_dim :] if self.residual == \"next_state\" else obs",
        "        return corrupted[..., : self.obs_dim] if self.residual == \"next_state\" else obs",
        ("tests/policies/test_decil.py::test_residual_adds_the_correction_to_what_it_names",),
    ),
    Mutation(
        "MOReL's learned reward left in standardized units",
        "sb3_decil/algorithms/morel.py",
        "            reward = reward * self.reward_scale + self.reward_mean",
        "            reward = reward",
        ("tests/algorithms/test_morel.py::test_learned_reward_fits_the_demo_rewards",),
    ),
    Mutation(
        "MOReL's threshold ignores threshold_scale",
        "sb3_decil/algorithms/morel.py",
        "        policy.threshold.fill_(float(disagreement.max()) * policy.threshold_scale)",
        "        policy.threshold.fill_(float(disagreement.max()))",
        ("tests/algorithms/test_morel.py::test_the_threshold_is_scaled_and_set_on_the_executed_steps_only",),
    ),
    Mutation(
        "DART's noise draws lose their correlations (transposed root)",
        "sb3_decil/algorithms/dart.py",
        "    return root @ rng.standard_normal(len(values))",
        "    return root.T @ rng.standard_normal(len(values))",
        ("tests/algorithms/test_dart.py::test_sample_noise_has_the_covariance_it_is_given",),
    ),
    Mutation(
        "DiffusionPolicy masks the action dims of learner rows instead",
        "sb3_decil/policies/diffusion.py",
        "            weight[:, self.act_dim :] = batch.action_executed[:, None].to(squared.dtype)",
        "            weight[:, : self.act_dim] = batch.action_executed[:, None].to(squared.dtype)",
        ("tests/policies/test_action_executed.py::test_diffusion_next_state_block_ignores_learner_rows",),
    ),
    Mutation(
        "DART's second call retrains on the new demos only",
        "sb3_decil/algorithms/dart.py",
        "        log = learner.learn_from_demos(data, **train_kwargs)",
        "        log = learner.learn_from_demos(new, **train_kwargs)",
        ("tests/algorithms/test_dart.py::test_a_second_learn_from_demos_retrains_on_all_the_data",),
    ),
    Mutation(
        "Discrete actions: predict samples when deterministic and takes the argmax otherwise",
        "sb3_decil/policies/base.py",
        "        if deterministic:\n            index = output.argmax(dim=-1)",
        "        if not deterministic:\n            index = output.argmax(dim=-1)",
        ("tests/policies/test_discrete_actions.py::test_deterministic_is_the_argmax_and_sampling_uses_the_policys_generator",),
    ),
    Mutation(
        "Discrete actions: cross-entropy replaced by nll_loss on raw logits (no log-softmax)",
        "sb3_decil/data/batch.py",
        "        return F.cross_entropy(output, self.act)",
        "        return F.nll_loss(output, self.act)",
        ("tests/policies/test_discrete_actions.py::test_the_discrete_loss_is_the_cross_entropy_of_the_logits",),
    ),
    Mutation(
        "Discrete actions: the sampler's softmax runs over the batch, not the logits of a row",
        "sb3_decil/policies/base.py",
        "            probabilities = torch.softmax(output.float(), dim=-1)",
        "            probabilities = torch.softmax(output.float(), dim=0)",
        ("tests/policies/test_discrete_actions.py::test_sampled_actions_follow_the_learned_probabilities_and_the_greedy_one_their_mode",),
    ),
    Mutation(
        "Discrete actions: sampling ignores the logits (uniform over the actions)",
        "sb3_decil/policies/base.py",
        "            probabilities = torch.softmax(output.float(), dim=-1)",
        "            probabilities = torch.ones_like(output.float())",
        ("tests/policies/test_discrete_actions.py::test_sampled_actions_follow_the_learned_probabilities_and_the_greedy_one_their_mode",),
    ),
    Mutation(
        "RecurrentBC's history is not restarted at episode_start",
        "sb3_decil/policies/recurrent_bc.py",
        "                history = torch.where(starts[:, None, None], fresh, history)",
        "                history = history",
        ("tests/data/test_time_order.py::test_recurrent_bc_windows_are_the_previous_steps_at_training_and_run_time",),
    ),
    Mutation(
        "RecurrentBC's noise augmentation is never added",
        "sb3_decil/data/noise.py",
        "    return windows + std * noise",
        "    return windows",
        ("tests/policies/test_recurrent_bc.py::test_each_window_gets_one_noise_level_and_its_copies_one_reading",),
    ),
    Mutation(
        "RecurrentBC's training windows newest first (time order reversed)",
        "sb3_decil/data/batch.py",
        "    back = np.arange(window - 1, -1, -1)",
        "    back = np.arange(window)",
        ("tests/policies/test_recurrent_bc.py::test_windows_are_the_episode_frame_stacks", "tests/data/test_time_order.py::test_recurrent_bc_windows_are_the_previous_steps_at_training_and_run_time"),
    ),
    Mutation(
        "NoisyBC-range: noise_std_max ignored (ratio 1, every row at noise_std)",
        "sb3_decil/data/noise.py",
        "        ratio = settings.noise_std_max / settings.noise_std",
        "        ratio = settings.noise_std / settings.noise_std",
        ("tests/policies/test_noisy_bc_range.py::test_each_row_draws_a_log_uniform_std_or_none",),
    ),
    Mutation(
        "ObservationNoise 'ou': the drift is redrawn every step (not correlated)",
        "sb3_decil/wrappers.py",
        "            self._drift = rho * self._drift + math.sqrt(1.0 - rho * rho) * shock",
        "            self._drift = shock",
        ("tests/test_sensor_noise_modes.py::test_ou_noise_has_the_stated_std_and_autocorrelation",),
    ),
    Mutation(
        "ObservationNoise 'outliers': outlier_rate ignored (always the default)",
        "sb3_decil/wrappers.py",
        "        rate, scale = self._outlier_rate, self._outlier_scale",
        "        rate, scale = DEFAULT_OUTLIER_RATE, self._outlier_scale",
        ("tests/test_sensor_noise_modes.py::test_outliers_rate_and_scale_are_settable",),
    ),
    Mutation(
        "learn_many: every run's generator seeded with the first run's seed",
        "sb3_decil/training.py",
        "        return [torch.Generator(device=device).manual_seed(int(s)) for s in seed]",
        "        return [torch.Generator(device=device).manual_seed(int(seed[0])) for s in seed]",
        ("tests/test_trainer.py::test_each_run_equals_training_it_alone",),
    ),
    Mutation(
        "learn_many: the runs' losses share one generator's draws",
        "sb3_decil/trainer.py",
        '            draws = [func(*args, **{**kwargs, "generator": g}) for g in self.generators]',
        '            draws = [func(*args, **{**kwargs, "generator": self.generators[0]})] * len(self.generators)',
        ("tests/test_trainer.py::test_each_run_draws_from_its_own_generator",),
    ),
    Mutation(
        "learn_many: every run gets the first run's batch order",
        "sb3_decil/training.py",
        "        order = torch.stack([torch.randperm(n, generator=g, device=device) for g in generator])",
        "        order = torch.randperm(n, generator=generator[0], device=device).expand(len(generator), -1)",
        ("tests/test_trainer.py::test_each_run_equals_training_it_alone",),
    ),
    Mutation(
        "checkpoint format 2: the metadata checksum is read but not verified",
        "sb3_decil/checkpoint.py",
        "    if header[CHECKSUM_KEY] != metadata_checksum(header):",
        "    if not header[CHECKSUM_KEY]:",
        ("tests/test_checkpoint.py::test_integrity_cannot_be_switched_off_or_bypassed",),
    ),
    Mutation(
        "CartPole expert ignores the pole's angular velocity",
        "sb3_decil/envs/cartpole.py",
        "CARTPOLE_GAINS = np.array([0.05, 0.1, 1.0, 0.5])",
        "CARTPOLE_GAINS = np.array([0.05, 0.1, 1.0, 0.0])",
        ("tests/envs/test_registry.py::test_the_cartpole_expert_is_a_discrete_sb3_policy_that_balances_500_steps",),
    ),
    Mutation(
        "Demos regroups interleaved episodes with an unstable sort (time order lost)",
        "sb3_decil/data/demos.py",
        'np.argsort(self.episode_index, kind="stable")',
        "np.argsort(self.episode_index)",
        ("tests/data/test_time_order.py::test_interleaved_vec_env_episodes_are_regrouped_in_time_order",),
    ),
    Mutation(
        "select_episodes sorts the selected rows (episodes chosen out of order get mixed)",
        "sb3_decil/data/demos.py",
        "        rows = np.concatenate(parts)",
        "        rows = np.sort(np.concatenate(parts))",
        ("tests/data/test_time_order.py::test_splits_keep_each_episode_whole_and_in_order",),
    ),
    Mutation(
        "from_imitation: an episode of Transitions ends one row before its done",
        "sb3_decil/data/demos.py",
        "        ends = dones[:-1] | np.any(obs[1:] != next_obs[:-1], axis=1)",
        "        ends = dones[1:] | np.any(obs[1:] != next_obs[:-1], axis=1)",
        ("tests/data/test_time_order.py::test_imitation_trajectories_and_their_flattened_transitions_stay_in_order",),
    ),
    Mutation(
        "stack_frames stacks newest first (time order reversed)",
        "sb3_decil/smoothing.py",
        "    frames = [stack(back) for back in range(n_frames - 1, -1, -1)]",
        "    frames = [stack(back) for back in range(n_frames)]",
        ("tests/data/test_time_order.py::test_frame_stacks_are_the_previous_steps_of_the_same_episode",),
    ),
    Mutation(
        "DeCIL's adaptive noise estimate from the first difference, not the second",
        "sb3_decil/policies/decil.py",
        "        curvature = torch.add(obs, previous, alpha=-2).add_(before)  # o_t - 2 o_{t-1} + o_{t-2}",
        "        curvature = obs - previous",
        ("tests/policies/test_formulas.py::test_the_adaptive_gain_is_the_documented_formula_term_by_term",),
    ),
    Mutation(
        "DeCIL's adaptive mismatch measured against o_{t-1}, not o_t",
        "sb3_decil/policies/decil.py",
        "        mismatch_var = mismatch_var + rates[:, :1] * (_bounded_square(innovation) - mismatch_var)",
        "        mismatch_var = mismatch_var + rates[:, :1] * (_bounded_square(innovation + obs - previous) - mismatch_var)",
        ("tests/policies/test_formulas.py::test_the_adaptive_gain_is_the_documented_formula_term_by_term",),
    ),
    Mutation(
        "DeCIL's residual choices swapped (next_state adds x_t, state the corrupted next state)",
        "sb3_decil/policies/decil.py",
        '        return corrupted[..., -self.obs_dim :] if self.residual == "next_state" else obs',
        '        return corrupted[..., -self.obs_dim :] if self.residual == "state" else obs',
        ("tests/policies/test_formulas.py::test_the_residual_adds_to_what_it_names_on_random_tensors",),
    ),
    Mutation(
        "DeCIL's trained filter (unroll) fits its estimate to the noisy reading, not the state",
        "sb3_decil/policies/decil.py",
        "            errors.append((memory[0] - states[:, k]).square().mean(dim=-1))",
        "            errors.append((memory[0] - observed[:, k]).square().mean(dim=-1))",
        ("tests/policies/test_decil_filter.py::test_unrolled_training_beats_the_adaptive_filter_of_the_default_training",),
    ),
    Mutation(
        "DeCIL's unrolled training ignores unroll_clean_fraction (always its default 0)",
        "sb3_decil/policies/decil.py",
        "            self.unroll_noise_std, self.unroll_noise_std_max, self.unroll_clean_fraction",
        "            self.unroll_noise_std, self.unroll_noise_std_max, 0.0",
        ("tests/policies/test_settings_honoured.py::test_changing_a_setting_changes_training_or_behaviour[DeCIL-unrolled-unroll_clean_fraction]",),
    ),
    Mutation(
        "DeCIL's filter returns its state in normalized units",
        "sb3_decil/policies/decil.py",
        "        return self._act(estimate), (self.obs_normalizer.unnormalize(estimate), *memory[1:])",
        "        return self._act(estimate), (estimate, *memory[1:])",
        ("tests/policies/test_decil_filter.py::test_filter_state_restarts_at_episode_start",),
    ),
    Mutation(
        "RecurrentBC's predict returns normalized actions (no un-normalization)",
        "sb3_decil/policies/recurrent_bc.py",
        "        return self.action_normalizer.unnormalize(output), (history.cpu().numpy(),)",
        "        return output, (history.cpu().numpy(),)",
        ("tests/policies/test_formulas.py::test_every_inference_path_returns_actions_in_the_envs_units[RecurrentBC]",),
    ),
    Mutation(
        "DiffusionPolicy's predict returns normalized actions (no un-normalization)",
        "sb3_decil/policies/diffusion.py",
        "        return self.action_normalizer.unnormalize(self._sample_actions(obs, deterministic))",
        "        return self._sample_actions(obs, deterministic)",
        ("tests/policies/test_formulas.py::test_every_inference_path_returns_actions_in_the_envs_units[DiffusionPolicy]",),
    ),
    Mutation(
        "NoisyBC's noise scaled by the variance noise_std^2, not the std",
        "sb3_decil/policies/noisy_bc.py",
        "            return obs + self.noise_std * noise",
        "            return obs + self.noise_std**2 * noise",
        ("tests/policies/test_formulas.py::test_noisy_bcs_loss_is_mse_on_inputs_plus_noise_std_times_the_generators_normals",),
    ),
    Mutation(
        "standard normalization adds the floor to the std instead of flooring it",
        "sb3_decil/nn.py",
        "            scale = torch.clamp(std, min=self.std_floor)",
        "            scale = std + self.std_floor",
        ("tests/policies/test_formulas.py::test_standard_normalization_divides_by_the_std_floored_in_raw_units",),
    ),
    Mutation(
        "MOReL's USAD disagreement is the mean pairwise distance, not the largest",
        "sb3_decil/algorithms/morel.py",
        "    return torch.cdist(rows, rows).amax(dim=(1, 2))",
        "    return torch.cdist(rows, rows).mean(dim=(1, 2))",
        ("tests/algorithms/test_morel.py::test_disagreement_is_the_largest_pairwise_distance",),
    ),
    Mutation(
        "MOReL's HALT rewards +halt_penalty (sign lost)",
        "sb3_decil/algorithms/morel.py",
        "            return self._state.copy(), -float(self.model.halt_penalty), True, False, info",
        "            return self._state.copy(), float(self.model.halt_penalty), True, False, info",
        ("tests/algorithms/test_morel.py::test_halt_triggers_off_data_and_not_on_data",),
    ),
    Mutation(
        "sensitivity ratio: the authors' protocol averages the per-state ratios too",
        "sb3_decil/contraction.py",
        '    ratio = per_state.mean() if protocol == "paper" else s_fd.mean() / s_f.mean()',
        "    ratio = per_state.mean()",
        ("tests/test_contraction.py::test_the_paper_averages_ratios_the_code_takes_a_ratio_of_means",),
    ),
    Mutation(
        "the exported graph does not clip actions to the action bounds",
        "sb3_decil/export.py",
        "        return (torch.minimum(torch.maximum(actions, low), high), *next_state)",
        "        return (actions, *next_state)",
        ("tests/test_export.py::test_exported_actions_agree_with_predict_on_random_observations[BC]",),
    ),
    Mutation(
        "the exported graph returns normalized actions (no un-normalization)",
        "sb3_decil/export.py",
        "        actions = self.policy.action_normalizer.unnormalize(output)",
        "        actions = output",
        ("tests/test_export.py::test_exported_actions_agree_with_predict_on_random_observations[DeCIL]",),
    ),
    Mutation(
        "OnnxPolicy ignores episode_start (an exported filter never restarts)",
        "sb3_decil/deploy.py",
        "        feeds: dict[str, np.ndarray] = {EPISODE_START: starts}",
        "        feeds: dict[str, np.ndarray] = {EPISODE_START: np.zeros_like(starts)}",
        ("tests/test_export.py::test_recurrent_exports_carry_their_state_along_noisy_episodes_with_restarts[DeCIL-adaptive]",),
    ),
)  # fmt: skip


def _copy_tree(target: Path) -> None:
    for name in (
        "sb3_decil",
        "tests",
        "benchmarks",
        "pyproject.toml",
        "README.md",
        "Makefile",
        "setup.cfg",
    ):
        source = ROOT / name
        if source.is_dir():
            # benchmarks' results/ and data/ (demo caches) are large and never imported;
            # sb3_decil/data and tests/data are code
            skipped = ("results", "data") if name == "benchmarks" else ()
            shutil.copytree(
                source, target / name, ignore=shutil.ignore_patterns("__pycache__", *skipped)
            )
        else:
            shutil.copy2(source, target / name)  # fmt: skip


def _run_tests(folder: Path, tests: tuple[str, ...]) -> bool:
    """True when the tests pass in ``folder`` (its package shadows the installed one)."""
    env = {**os.environ, "PYTHONPATH": str(folder), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q", "-x", *tests],
        cwd=folder, env=env, capture_output=True, text=True, timeout=1800,
    )  # fmt: skip
    return done.returncode == 0


def check(mutation: Mutation) -> dict[str, object]:
    """Run ``mutation``'s tests on a clean copy and on the mutated copy."""
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="sb3_decil_mutant_") as temp:
        folder = Path(temp)
        _copy_tree(folder)
        source = folder / mutation.path
        text = source.read_text()
        if text.count(mutation.old) != 1:
            return {"status": "not applicable (source changed)", "seconds": 0.0}
        clean_passes = _run_tests(folder, mutation.tests)
        source.write_text(text.replace(mutation.old, mutation.new))
        mutant_passes = _run_tests(folder, mutation.tests)
    if not clean_passes:
        status = "tests fail without the mutation"
    else:
        status = "missed" if mutant_passes else "caught"
    return {"status": status, "seconds": time.perf_counter() - start}


def _existing_rows(path: Path) -> dict[str, str]:
    """Mutation name -> its table row in an earlier report at ``path`` (empty if none)."""
    if not path.exists():
        return {}
    names = {m.name for m in MUTATIONS}
    rows = {}
    for line in path.read_text().splitlines():
        name = line.split(" | ")[0].removeprefix("| ")
        if name in names:
            rows[name] = line
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.mutations", description=__doc__)
    parser.add_argument("--only", nargs="+", help="names (substrings) of the mutations to run")
    parser.add_argument("--out", type=Path, default=RESULTS / "mutations.md")
    args = parser.parse_args()
    chosen = [m for m in MUTATIONS if not args.only or any(s in m.name for s in args.only)]
    if not chosen:
        parser.error(f"no mutation matches {args.only}")
    # With --only, the other mutations keep their rows from the existing report.
    rows = _existing_rows(args.out) if args.only else {}
    for mutation in chosen:
        result = check(mutation)
        print(f"{result['status']:>10}  {mutation.name} ({result['seconds']:.0f} s)", flush=True)
        tests = "<br>".join(f"`{t}`" for t in mutation.tests)
        rows[mutation.name] = (
            f"| {mutation.name} | `{mutation.path}` | {tests} | {result['status']} | {result['seconds']:.0f} |"
        )
    rows = [rows[m.name] for m in MUTATIONS if m.name in rows]
    caught = sum("| caught |" in row for row in rows)
    total = sum(float(row.rsplit("|", 2)[1]) for row in rows)
    lines = [
        "# Mutation check",
        "",
        "Generated by `python -m benchmarks.mutations` (`make mutants`; `--only NAME` reruns some rows):",
        "each mutation is applied alone to a copy of the code, and the tests named with it run on",
        "the clean copy (they must pass) and on the mutated copy (they must fail).",
        "",
        f"**{caught} of {len(rows)} caught**; the rows took {total:.0f} s in all (the s column: both",
        "test runs of a row, on this machine).",
        "",
        "| mutation | file | tests run | result | s |",
        "|---|---|---|---|---|",
        *rows,
        "",
    ]  # fmt: skip
    args.out.write_text("\n".join(lines))
    print(f"{caught} of {len(rows)} caught; wrote {args.out}")


if __name__ == "__main__":
    main()
