"""Mutation check: each one-line bug below, applied to a copy of the package, must make the fast
test tier (``pytest -m "not slow"``) fail.

    python tests/mutants.py                 # every mutation, two at a time
    python tests/mutants.py --list          # the mutations
    python tests/mutants.py --only NAME ... # some of them
    python tests/mutants.py --jobs 1

For each mutation the package is copied to a temporary folder, the line is rewritten there (the
mutation's `old` text must occur exactly once in its file, so an edit of the package that
removes it makes this script fail instead of silently testing nothing), and pytest runs from
that folder with it first on PYTHONPATH: first the mutation's killer tests with ``-x``, then, if
they pass, the whole fast tier. The mutation is killed when pytest fails. At the end the tests
that killed run once on an unmodified copy and must pass (a test that fails anyway kills
nothing). The runs share one fresh persistent compilation cache, in process too (``tests/suite_cache.py``). Exit
status 0 only when every mutation is killed by a test that passes without it.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import suite_cache

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"
PACKAGE = ROOT / "upq_jax"


@dataclasses.dataclass(frozen=True)
class Mutant:
    name: str
    kind: str  # sign, state, axis, constant, swap, drop
    path: str  # inside upq_jax/
    old: str
    new: str
    killers: tuple[str, ...]  # test files (or file::test ids) expected to fail, run first


M = Mutant
UPQ = ("test_updates_numpy.py::test_upq_update_matches_numpy",)
SAC = ("test_updates_numpy.py::test_single_member_update_is_plain_sac",)
CQL = ("test_updates_numpy.py::test_cql_update_matches_numpy",)
MIX = ("test_ensemble.py::test_mixture_moments_match_numpy",)
EVAL = ("test_evaluate.py",)
DENS = ("test_density.py::test_loss_and_priorities_match_numpy",)
PRIO = ("test_finetune.py::test_train_step_writes_density_priorities_of_the_net_before_its_update",)
GATHER = ("test_replay.py::test_gather_and_modes_return_the_indexed_transitions",)
STAGGER = ("test_stagger.py::test_staggered_epochs_make_the_sequential_runs",)
MUTANTS = [
    # ---- agents/ensemble.py (Eq. 1-3)
    M("eval-mean-of-tanh", "swap", "agents/ensemble.py", "return jnp.tanh(jnp.mean(mu, axis=0))",
      "return jnp.mean(jnp.tanh(mu), axis=0)", EVAL),
    M("mixture-var-without-spread", "drop", "agents/ensemble.py",
      "var_e = jnp.mean(jnp.exp(2.0 * log_std), axis=0) + jnp.mean((mu - mu_e) ** 2, axis=0)",
      "var_e = jnp.mean(jnp.exp(2.0 * log_std), axis=0)", MIX),
    M("mixture-var-of-std", "constant", "agents/ensemble.py", "var_e = jnp.mean(jnp.exp(2.0 * log_std), axis=0)",
      "var_e = jnp.mean(jnp.exp(log_std), axis=0)", MIX),
    M("uncertainty-mean-over-all-axes", "axis", "agents/ensemble.py", "mean = jnp.mean(q, axis=0, keepdims=True)",
      "mean = jnp.mean(q, keepdims=True)", UPQ),
    M("member-q-max-of-twins", "sign", "agents/ensemble.py", "return jnp.min(twin_q, axis=1)",
      "return jnp.max(twin_q, axis=1)", UPQ),
    # ---- agents/upq.py (Eq. 4-6)
    M("upq-next-actions-at-s", "state", "agents/upq.py",
      "sample_ensemble_action(spec.actor_apply, state.actor, batch.next_obs, k_next)",
      "sample_ensemble_action(spec.actor_apply, state.actor, batch.obs, k_next)", UPQ),
    M("upq-beta-sign", "sign", "agents/upq.py", "* next_log_prob - hparams.beta * u_next",
      "* next_log_prob + hparams.beta * u_next", UPQ),
    M("upq-target-without-alpha", "drop", "agents/upq.py", "v_next - jnp.exp(state.log_alpha) * next_log_prob",
      "v_next - next_log_prob", UPQ),
    M("upq-done-from-truncated", "swap", "agents/upq.py", "not_done = 1.0 - batch.terminated.astype(jnp.float32)",
      "not_done = 1.0 - batch.truncated.astype(jnp.float32)", UPQ),
    M("upq-target-from-online-critic", "state", "agents/upq.py",
      "apply_members(spec.critic_apply, state.target_critic, batch.next_obs, next_action)",
      "apply_members(spec.critic_apply, state.critic, batch.next_obs, next_action)", UPQ),
    M("upq-target-modes-swapped", "swap", "agents/upq.py",
      'v_next = q_next if state.config.target == "member" else ensemble_q(q_next)[None]',
      'v_next = ensemble_q(q_next)[None] if state.config.target == "member" else q_next', UPQ),
    M("upq-critic-loss-mean-not-sum", "drop", "agents/upq.py", "return jnp.sum(per_head), (q, jnp.mean(per_head))",
      "return jnp.mean(per_head), (q, jnp.mean(per_head))", UPQ),
    M("upq-target-without-gamma", "drop", "agents/upq.py", "y = batch.reward + hparams.gamma * not_done * v_next",
      "y = batch.reward + not_done * v_next", UPQ),
    M("upq-actor-against-target-critic", "state", "agents/upq.py",
      "apply_members(spec.critic_apply, state.critic, batch.obs, a)",
      "apply_members(spec.critic_apply, state.target_critic, batch.obs, a)", UPQ),
    # ---- agents/cql.py
    M("cql-importance-weights-swapped", "swap", "agents/cql.py",
      "q_next - next_log_probs[None], q_curr - curr_log_probs[None]",
      "q_next - curr_log_probs[None], q_curr - next_log_probs[None]", CQL),
    M("cql-uniform-density-sign", "sign", "agents/cql.py", "q_random - action_dim * jnp.log(0.5)",
      "q_random + action_dim * jnp.log(0.5)", CQL),
    M("cql-next-actions-at-swapped", "swap", "agents/cql.py",
      'next_eval_obs = batch.next_obs if cfg.next_actions_at == "next_obs" else batch.obs',
      'next_eval_obs = batch.obs if cfg.next_actions_at == "next_obs" else batch.next_obs', CQL),
    M("cql-bc-phase-inverted", "sign", "agents/cql.py", "in_bc = state.step < cfg.bc_steps",
      "in_bc = state.step >= cfg.bc_steps", CQL),
    M("cql-backup-flag-inverted", "sign", "agents/cql.py", "if not cfg.deterministic_backup:",
      "if cfg.deterministic_backup:", CQL),
    M("cql-target-from-online-critic", "state", "agents/cql.py",
      "jnp.min(spec.critic_apply(state.target_critic, batch.next_obs, a_next), axis=0)",
      "jnp.min(spec.critic_apply(state.critic, batch.next_obs, a_next), axis=0)", CQL),
    M("cql-logsumexp-without-temperature", "drop", "agents/cql.py",
      "lse = temperature * jax.nn.logsumexp(cat / temperature, axis=1)", "lse = jax.nn.logsumexp(cat, axis=1)",
      CQL),
    M("cql-logsumexp-over-batch", "axis", "agents/cql.py",
      "lse = temperature * jax.nn.logsumexp(cat / temperature, axis=1)",
      "lse = temperature * jax.nn.logsumexp(cat / temperature, axis=-1)", CQL),
    M("cql-lagrange-sign", "sign", "agents/cql.py", "lambda lap: -0.5 * jnp.sum(", "lambda lap: 0.5 * jnp.sum(",
      ("test_updates_numpy.py::test_lagrange_multiplier_rises_above_the_threshold_and_falls_below",)),
    M("cql-next-actions-from-pi-at-s", "state", "agents/cql.py",
      "tanh_gaussian_sample(k_next, mu_next, std_next, (num_random,))",
      "tanh_gaussian_sample(k_next, mu, std, (num_random,))", CQL),
    M("cql-without-min-q-weight", "drop", "agents/cql.py", "penalty = hparams.min_q_weight * gap  # [2]",
      "penalty = gap  # [2]", CQL),
    M("cql-cloning-through-the-critic", "drop", "agents/cql.py",
      "a_q = jnp.where(in_bc, jax.lax.stop_gradient(a), a)", "a_q = a",
      ("test_cql.py::test_the_cloning_steps_actor_does_not_depend_on_the_critic",)),
    # ---- shared primitives the updates use
    M("soft-update-swapped", "swap", "optim.py", "lambda t, o: t + tau * (o - t)", "lambda t, o: o + tau * (t - o)",
      UPQ),
    M("temperature-loss-sign", "sign", "optim.py", "jax.grad(lambda la: -jnp.mean(la *",
      "jax.grad(lambda la: jnp.mean(la *", UPQ),
    M("tanh-log-det-sign", "sign", "distributions.py", "return gaussian_log_prob(u, mu, std) - tanh_log_det(u)",
      "return gaussian_log_prob(u, mu, std) + tanh_log_det(u)",
      ("test_ensemble.py::test_tanh_gaussian_log_prob_is_change_of_variables",)),
    M("bfloat16-result-rounded", "constant", "networks.py",
      "dimension_numbers,\n" + " " * 39 + "preferred_element_type=jnp.float32)",
      "dimension_numbers,\n" + " " * 39 + "preferred_element_type=jnp.bfloat16)",
      ("test_precision.py::test_bfloat16_rounds_the_matmul_operands_and_keeps_float32_elsewhere",)),
    M("bfloat16-activations-in-float32", "constant", "networks.py",
      '{"bfloat16-activations": jnp.bfloat16,', '{"bfloat16-activations": jnp.float32,',
      ("test_precision.py::test_low_precision_activations_keep_the_hidden_layers_low_and_the_output_in_float32",)),
    M("float16-weight-gradient-rounded", "constant", "networks.py",
      "preferred_element_type=jnp.float32).astype(kernel.dtype)", "preferred_element_type=dtype).astype(kernel.dtype)",
      ("test_precision.py::test_float16_activations_keep_weight_gradients_below_float16s_range",)),
    # ---- replay/density.py
    M("priority-temperature-inverted", "constant", "replay/density.py", "inv_t = 1.0 / hparams.temperature",
      "inv_t = hparams.temperature", DENS),
    M("priority-normalised-by-the-batch", "state", "replay/density.py", "p = w / (jnp.mean(w_off) + hparams.eps)",
      "p = w / (jnp.mean(w) + hparams.eps)", DENS),
    M("priority-upper-clip", "constant", "replay/density.py", "PRIORITY_MAX = 1e3", "PRIORITY_MAX = 1e4", DENS),
    M("priority-lower-clip", "constant", "replay/density.py", "PRIORITY_MIN = 1e-3", "PRIORITY_MIN = 1e-4", DENS),
    M("density-loss-sides-swapped", "swap", "replay/density.py", "return js_loss(w_off, w_on, hparams.eps)",
      "return js_loss(w_on, w_off, hparams.eps)", DENS),
    # ---- replay/buffer.py
    M("replay-first-repeat-wins", "sign", "replay/buffer.py", "(order[:, None] < order[None, :])",
      "(order[:, None] > order[None, :])",
      ("test_replay.py::test_running_max_grows_with_rewrites",)),
    M("replay-initial-priority-fraction-swapped", "swap", "replay/buffer.py",
      "m * f / ((1.0 - f) * steps_per_epoch)", "m * (1.0 - f) / (f * steps_per_epoch)",
      ("test_replay.py::test_initial_priority_gives_online_fraction_after_one_epoch",)),
    M("replay-online-index-without-offset", "drop", "replay/buffer.py",
      "return jax.tree.map(lambda x: x[slots], state.online), state.n_offline + slots",
      "return jax.tree.map(lambda x: x[slots], state.online), slots", GATHER),
    M("replay-count-off-by-one", "constant", "replay/buffer.py", "count=jnp.minimum(state.count + k, c)",
      "count=jnp.minimum(state.count + k, c - 1)",
      ("test_replay.py::test_ring_wraparound_and_capacity",)),
    M("replay-gather-boundary", "sign", "replay/buffer.py", "mask = (indices < m).reshape(",
      "mask = (indices <= m).reshape(", GATHER),
    # ---- training/finetune.py (the fine-tuning loop)
    M("priorities-from-the-updated-net", "state", "training/finetune.py",
      "prio = density.priorities(dens, batch.obs",
      "prio = density.priorities(density.update(dens, off, on, hp.density)[0], batch.obs", PRIO),
    M("priorities-normalised-by-online-batch", "swap", "training/finetune.py",
      "batch.obs, batch.action, off.obs, off.action, hp.density)", "batch.obs, batch.action, on.obs, on.action, "
      "hp.density)", PRIO),
    M("priorities-written-to-other-indices", "swap", "training/finetune.py",
      "rep = replay.set_priorities(rep, idx, prio)", "rep = replay.set_priorities(rep, idx[::-1], prio)", PRIO),
    M("collection-plays-the-mean-action", "drop", "training/finetune.py",
      "action, _ = tanh_gaussian_sample(key, mu_e, std_e)", "action = jnp.tanh(mu_e)",
      ("test_finetune.py::test_sweep_equals_separate_runs",)),
    M("train-ignores-n-chunks", "constant", "training/finetune.py",
      "jax.lax.fori_loop(0, n_chunks, chunk, (inner, zeros))", "jax.lax.fori_loop(0, 1, chunk, (inner, zeros))",
      ("test_finetune.py::test_sweep_equals_separate_runs",)),
    # ---- training/stagger.py (the staggered schedule) and the collection beside the updates
    M("beside-collects-with-the-trainers-policy", "swap", "training/finetune.py",
      "actions.append(_collection_action(spec, collector.agent.actor, c_env.obs, k_c, loop))",
      "actions.append(_collection_action(spec, actor, c_env.obs, k_c, loop))", STAGGER),
    M("staggered-halves-swap-evaluation-keys", "swap", "training/stagger.py",
      "keys_a, keys_b = ((k,) for k in halves(eval_keys))", "keys_b, keys_a = ((k,) for k in halves(eval_keys))",
      STAGGER),
    M("staggered-collection-ahead-forgotten", "state", "training/stagger.py",
      "a, b, stats_a = state.a, state.b, state.ahead",
      "a, b, stats_a = state.a, state.b, jax.tree.map(jnp.zeros_like, state.ahead)", STAGGER),
    M("first-epoch-multiplier-dropped", "drop", "pipeline/stages.py",
      "n_chunks = cfg.first_epoch_multiplier if e == 0 else 1", "n_chunks = 1",
      ("test_pipeline.py::test_finetune_stage_runs_the_first_epoch_first_epoch_multiplier_times",
       "test_pipeline.py::test_run_end_to_end_then_cached")),
    M("finetune-episodes-run-on", "drop", "pipeline/sweep.py", "reset_each_epoch=cfg.reset_each_epoch)",
      "reset_each_epoch=False)",
      ("test_pipeline.py::test_finetune_stage_runs_the_first_epoch_first_epoch_multiplier_times",)),
    M("compiled-ahead-never-used", "drop", "pipeline/stages.py",
      'train_eval_fn = compile_ahead.prefer(compiled.get("train_eval_fn"), sw.train_eval_fn)',
      "train_eval_fn = sw.train_eval_fn",
      ("test_compile_ahead.py::test_the_stage_calls_the_programs_compiled_ahead",)),
    M("pretrain-q-divergence-unchecked", "drop", "pipeline/stages.py",
      "        check=diverging,\n", "",
      ("test_pipeline.py::test_pretraining_stops_when_an_agents_q_leaves_the_reward_bound",)),
    M("stopping-epoch-row-dropped", "drop", "training/runner.py",
      "if nonfinite is None:  # the metrics that stop the run", "if False:  # the metrics that stop the run",
      ("test_runner.py::test_a_check_message_stops_the_run_like_a_non_finite_metric",)),
    M("cql-log-std-floor-not-passed", "drop", "pipeline/stages.py",
      "cfg.precision, cfg.log_std_min)", "cfg.precision)",
      ("test_pipeline.py::test_pretraining_trains_its_actors_with_the_log_std_floor_asked_for",)),
    M("shipped-ensemble-not-packed", "drop", "training/pretrain.py",
      "return save_params(out or path, params, meta, packed=half)", "return save_params(out or path, params, meta)",
      ("test_publish.py::test_a_publish_that_fails_leaves_the_published_folder_and_ensemble_as_they_were",)),
    M("packed-byte-planes-not-regrouped", "axis", "checkpoint.py",
      "np.ascontiguousarray(np.asarray(planes, np.uint8).T)", "np.ascontiguousarray(np.asarray(planes, np.uint8))",
      ("test_runner.py::test_packed_params_read_back_bit_for_bit_and_smaller",)),
    M("critic-ignores-obs-normalisation", "drop", "networks.py",
      "apply({\"params\": params}, self.normalize(obs),", "apply({\"params\": params}, obs,",
      ("test_cql.py::test_normalised_agents_see_the_observation_less_its_mean_over_its_std",)),
    M("ensemble-loses-obs-normalisation", "drop", "training/pretrain.py",
      'obs_mean=meta.get("obs_mean"), obs_std=meta.get("obs_std"))', ")",
      ("test_pipeline.py::test_pretraining_with_normalised_observations_ships_its_constants_to_fine_tuning",)),
    M("compile-ahead-spec-not-normalised", "drop", "pipeline/compile_ahead.py",
      "return pretrain.obs_normalization(dataset, spec) if st.pretrain.normalize_obs else spec", "return spec",
      ("test_pipeline.py::test_pretraining_with_normalised_observations_ships_its_constants_to_fine_tuning",)),
    M("sweep-density-init-dropped", "drop", "pipeline/sweep.py",
      "density_init=cfg.density_init)", ")",
      ("test_finetune.py::test_the_sweeps_density_nets_start_as_the_setting_says",)),
    M("rlkit-init-reads-the-input-width", "axis", "networks.py",
      "bound = 1.0 / math.sqrt(shape[-1])", "bound = 1.0 / math.sqrt(shape[0])",
      ("test_density.py::test_init_schemes_draw_their_references_bounds",)),
    M("pretrain-net-init-dropped", "drop", "pipeline/stages.py",
      "cfg.bc_steps, cfg.net_init)", "cfg.bc_steps)",
      ("test_pipeline.py::test_the_pretraining_stage_gives_cql_every_setting_of_its_section",)),
    M("rlkit-hidden-biases-zero", "constant", "networks.py",
      "jnp.full(bias.shape, hidden_bias, bias.dtype)", "jnp.zeros(bias.shape, bias.dtype)",
      ("test_cql.py::test_rlkit_init_starts_the_networks_as_the_official_cql_code",)),
    M("task-preset-settings-ignored", "drop", "config.py",
      "own = TASK_SETTINGS.get((name, task), {})", "own = {}",
      ("test_cli_edges.py::test_a_tasks_own_preset_settings_are_its_defaults_and_an_option_overrides_them",)),
    M("cli-preset-without-its-task", "drop", "cli.py",
      "data, pre, fine = C.preset(*_preset_from_argv(argv))", "data, pre, fine = C.preset(_preset_from_argv(argv)[0])",
      ("test_cli_edges.py::test_a_tasks_own_preset_settings_are_its_defaults_and_an_option_overrides_them",)),
    M("actor-log-std-floor-fixed", "constant", "networks.py",
      "jnp.clip(log_std, self.log_std_min, LOG_STD_MAX)", "jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)",
      ("test_cql.py::test_the_actor_clips_its_log_std_at_the_specs_floor",)),
    M("compile-thread-a-daemon", "drop", "pipeline/compile_ahead.py",
      'threading.Thread(target=work, name="compile-ahead").start()',
      'threading.Thread(target=work, name="compile-ahead", daemon=True).start()',
      ("test_compile_ahead.py::test_a_run_stopped_during_the_compile_exits_as_it_would_have",)),
    M("compiled-ahead-for-other-shapes", "drop", "pipeline/compile_ahead.py",
      "            return jitted(*args)\n", "            raise\n",
      ("test_compile_ahead.py::test_prefer_calls_the_executable_for_its_shapes_and_the_jitted_function_for_others",)),
    M("collection-keeps-the-running-episode", "drop", "training/finetune.py",
      "env_state = env.reset(k_reset, loop.num_envs)", "env_state = env_state",
      ("test_stagger.py::test_a_collection_beside_training_is_the_collection_alone",)),
    # ---- training/evaluate.py and pretraining's evaluation
    M("eval-plays-on-after-termination", "drop", "training/evaluate.py",
      "return state, ret, length, alive & ~(tr.terminated | tr.truncated)",
      "return state, ret, length, alive & ~tr.truncated", EVAL),
    M("pretrain-eval-agents-transposed", "axis", "training/pretrain.py",
      "(actor, obs[: n * e].reshape(n, e, -1))", "(actor, obs[: n * e].reshape(e, n, -1).swapaxes(0, 1))", EVAL),
    M("pretrain-eval-rows-swapped", "swap", "training/pretrain.py",
      "return ret[: n * e].reshape(n, e), ret[n * e :]", "return ret[e:].reshape(n, e), ret[:e]", EVAL),
    # ---- training/runner.py (evaluations that run on behind the epochs)
    M("checkpoint-before-the-running-evaluation", "drop", "training/runner.py",
      "settle(block=save or done == loop.n_epochs)", "settle(block=done == loop.n_epochs)",
      ("test_runner.py::test_a_checkpoint_and_ctrl_c_wait_for_the_running_evaluation",)),
    M("late-evaluation-not-rewritten", "drop", "training/runner.py",
      "metrics_file.write(rows, since=dirty)", "metrics_file.write(rows)",
      ("test_runner.py::test_a_running_evaluation_lets_the_next_epochs_train_and_lands_in_its_row",)),
    M("background-checkpoint-not-awaited", "drop", "training/runner.py",
      "            ckpt.wait()  # a checkpoint written", "            pass  # a checkpoint written",
      ("test_runner.py::test_a_background_checkpoint_is_on_disk_before_the_run_returns_or_raises",)),
    M("fingerprint-hashes-the-data-path", "swap", "pipeline/folder.py",
      "return C.fingerprint(cfg, data_identity(data)), C.fingerprint(cfg, data)",
      "return C.fingerprint(cfg, data), C.fingerprint(cfg, data)",
      ("test_pipeline.py::test_the_same_data_elsewhere_is_the_same_stage_and_older_fingerprints_count",)),
    M("cache-keeps-unlocked-entries", "drop", "compile_cache.py",
      "        drop_unlocked_entries(target)", "        pass",
      ("test_compile_cache.py::test_entries_written_without_the_limit_are_removed_so_new_ones_can_be_written",)),
    M("critic-extremes-last-not-largest", "drop", "pipeline/report.py",
      "cell[key] = max(cell.get(key, -np.inf), v)", "cell[key] = v",
      ("test_pipeline.py::test_summary_rows_match_table1s_definitions",)),
    # ---- pipeline/restore.py (a published pretraining taken up again)
    M("restore-on-other-data", "drop", "pipeline/restore.py",
      "    if any(before.get(k) != here[k] for k in SAME_DATA):", "    if False:",
      ("test_restore.py::test_refuses_what_is_not_this_runs_pretraining",)),
    M("restore-keeps-the-published-fingerprint", "swap", "pipeline/restore.py",
      "    fp = pretrain_fingerprints(st.pretrain, data)[0]", "    fp = done.get(\"fingerprint\")",
      ("test_restore.py::test_restores_the_records_and_the_ensemble_under_this_runs_fingerprint",)),
    # ---- data/generate (dataset generation)
    M("dataset-policy-on-the-default-device", "state", "data/generate/recipes.py",
      "with jax.default_device(_device(where)):", "with jax.default_device(None):",
      ("test_generate.py::test_the_behaviour_policy_runs_on_the_cpu_beside_c_mujoco",)),
    M("dataset-policy-by-xla-matmul", "swap", "data/generate/rollout.py",
      "actor = fixed_order_actor if machine_independent(env.backend) else spec.actor_apply",
      "actor = spec.actor_apply",
      ("test_generate.py::test_the_rollout_samples_from_the_fixed_order_policy",)),
    M("fixed-order-dense-as-a-matmul", "swap", "data/generate/rollout.py",
      "    out, _ = jax.lax.scan(add, jnp.broadcast_to(bias, (x.shape[0],) + bias.shape), (x.T, kernel))\n"
      "    return out",
      "    return x @ kernel + bias",
      ("test_generate.py::test_the_behaviour_policy_sums_its_matmuls_in_a_fixed_order",)),
]


def copy_package(dest: Path) -> None:
    shutil.copytree(PACKAGE, dest / "upq_jax", ignore=shutil.ignore_patterns("__pycache__"))


def apply(m: Mutant, dest: Path) -> None:
    path = dest / "upq_jax" / m.path
    path.write_text(path.read_text().replace(m.old, m.new, 1))


def imports_the_copy(cwd: Path) -> bool:
    """Whether a Python started as the pytest runs are imports upq_jax from the copy in `cwd`."""
    env = {**os.environ, "PYTHONPATH": str(cwd) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = subprocess.run([sys.executable, "-c", "import upq_jax.agents.upq as m; print(m.__file__)"], cwd=cwd,
                         env=env, capture_output=True, text=True).stdout.strip()
    return Path(out).resolve().is_relative_to(cwd.resolve())


def fast_tier_files() -> list[str]:
    return sorted(p.name for p in TESTS.glob("test_*.py"))


def pytest(files, cwd: Path, timeout: int, stop_first: bool = True) -> tuple[int, str, float]:
    """pytest (-x) on the fast tier of `files` with the package copy in `cwd` first on the path."""
    env = {**os.environ, "PYTHONPATH": str(cwd) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-m", "pytest", *(["-x"] if stop_first else []), "-q", "-m", "not slow", "-n", "0",
           "-p", "no:cacheprovider", "-o", "addopts=", "-rfE", *[str(TESTS / f) for f in files]]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
        return proc.returncode, proc.stdout + proc.stderr, time.perf_counter() - t0
    except subprocess.TimeoutExpired:
        return -1, f"timed out after {timeout} s", time.perf_counter() - t0


def first_failure(out: str) -> str:
    hit = re.search(r"^(FAILED|ERROR) \S*?(tests/\S+)", out, re.M)
    return hit.group(2) if hit else out.strip().splitlines()[-1] if out.strip() else "(no output)"


def run_mutant(m: Mutant, timeout: int) -> dict:
    with tempfile.TemporaryDirectory(prefix=f"mutant-{m.name}-") as tmp:
        dest = Path(tmp)
        copy_package(dest)
        apply(m, dest)
        rc, out, wall = pytest(m.killers, dest, timeout)
        stage = "killers"
        if rc == 0:  # the killers missed it: the rest of the fast tier
            rest = [f for f in fast_tier_files() if f not in m.killers]  # a killer test's file runs whole
            rc, out, more = pytest(rest, dest, timeout)
            wall, stage = wall + more, "rest of the fast tier"
    killed = rc != 0 and rc != -1
    return {"name": m.name, "killed": killed, "rc": rc, "by": first_failure(out) if killed else None,
            "stage": stage, "wall_s": wall, "tail": "" if killed else out[-3000:]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--list", action="store_true", help="list the mutations and exit")
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run these mutations only")
    ap.add_argument("--jobs", type=int, default=2, help="mutations run at once (default 2)")
    ap.add_argument("--no-clean-check", action="store_true",
                    help="skip running the killing tests on the unmodified package at the end")
    ap.add_argument("--timeout", type=int, default=1200, help="seconds per pytest run")
    args = ap.parse_args(argv)
    names = [m.name for m in MUTANTS]
    assert len(set(names)) == len(names), "mutation names must be unique"
    if args.list:
        for m in MUTANTS:
            print(f"{m.name:45s} {m.kind:8s} upq_jax/{m.path}: {m.old!r} -> {m.new!r}")
        return 0
    chosen = MUTANTS if not args.only else [m for m in MUTANTS if m.name in args.only]
    unknown = set(args.only or ()) - set(names)
    if unknown:
        print(f"unknown mutations: {sorted(unknown)}", file=sys.stderr)
        return 2
    problems = [f"killer tests/{f} does not exist" for m in chosen for f in m.killers
                if not (TESTS / f.split("::")[0]).is_file()]
    for m in chosen:  # every mutated line must still be in the package
        n = (PACKAGE / m.path).read_text().count(m.old)
        if n != 1:
            problems.append(f"{m.name}: {m.old!r} occurs {n} times in upq_jax/{m.path} (need exactly once)")
    if problems:
        print("\n".join(problems), file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="mutant-path-") as tmp:
        copy_package(Path(tmp))
        if not imports_the_copy(Path(tmp)):
            print("a pytest run would not import the package copy (check PYTHONPATH and the install)", file=sys.stderr)
            return 2
    suite_cache.invocation_dir()  # one fresh cache for every run below, removed at exit
    os.environ[suite_cache.IN_PROCESS_ENV] = "1"  # in process too: short runs (a crash would count as a kill)
    t0 = time.perf_counter()
    results = []
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        for r in pool.map(lambda m: run_mutant(m, args.timeout), chosen):
            results.append(r)
            verdict = f"killed by {r['by']}" if r["killed"] else f"SURVIVED (rc {r['rc']})"
            note = "" if r["stage"] == "killers" or not r["killed"] else " (not by its killer files)"
            print(f"{r['name']:45s} {verdict}{note} [{r['wall_s']:.0f} s]", flush=True)
    survived = [r for r in results if not r["killed"]]
    for r in survived:
        print(f"\n--- {r['name']} survived; pytest's last output:\n{r['tail']}", file=sys.stderr)
    print(f"{len(results) - len(survived)} of {len(results)} mutations killed in {time.perf_counter() - t0:.0f} s")
    if survived:
        return 1
    ids = {r["by"] for r in results if r["by"] and r["by"].startswith("tests/")}
    killing = sorted({k.split("[")[0] if "[" in k and not k.endswith("]") else k for k in ids})  # ids with spaces
    if args.no_clean_check or not killing:
        return 0
    with tempfile.TemporaryDirectory(prefix="mutant-clean-") as tmp:  # a kill counts only if its test passes
        copy_package(Path(tmp))
        rc, out, wall = pytest([k.removeprefix("tests/") for k in killing], Path(tmp), args.timeout, stop_first=False)
    print(f"the {len(killing)} killing tests on the unmodified package: {'pass' if rc == 0 else 'FAIL'} ({wall:.0f} s)")
    if rc != 0:
        print(out[-4000:], file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
