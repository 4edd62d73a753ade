"""The PPO model a refinement trains: arenas, reward shaping, the clone's weights and the BC regulariser.

:func:`build_model` makes a :class:`~opfor.refinement.ppo.RefinePPO` over ``config.envs``
kill-boxes seen through the policy's history window (:func:`opfor.policies.make_env`), with the
``retain.penalty`` wrapper when asked for, loads the source run's policy *and* value weights, and
attaches the BC regulariser when a dataset is used.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from opfor.errors import OpforError
from opfor.policies import OpforPolicy, make_env
from opfor.refinement.config import ppo_learning_rate
from opfor.refinement.plan import Plan
from opfor.refinement.ppo import BCRegulariser, RefinePPO, bc_rows
from opfor.threads import use_torch_threads


def build_model(plan: Plan, start: int, tb_dir: Path) -> RefinePPO:
    """The model of ``plan``, its arenas seeded for a (re)start at ``start`` decisions."""
    cfg = plan.config
    use_torch_threads(cfg.threads)
    # A resumed run reseeds from the step count so its new episodes differ from the first start's.
    seed = cfg.seed + start
    env = make_env(
        plan.policy_config,
        cfg.envs,
        arena=plan.arena,
        seed=seed,
        subprocess=cfg.subprocess,
        wrapper=_wrapper(plan),
    )
    p = cfg.ppo
    lr = ppo_learning_rate(p, plan.policy_config.kind)
    model = RefinePPO(
        OpforPolicy,
        env,
        # SB3 calls a schedule with the fraction of the run left; resumed runs keep their place.
        learning_rate=(lambda left: lr * left) if p.anneal_lr else lr,
        n_steps=p.n_steps,
        batch_size=p.batch_size,
        n_epochs=p.n_epochs,
        gamma=p.gamma,
        gae_lambda=p.gae_lambda,
        clip_range=p.clip_range,
        normalize_advantage=p.normalize_advantage,
        ent_coef=p.ent_coef,
        vf_coef=p.vf_coef,
        max_grad_norm=p.max_grad_norm,
        target_kl=p.target_kl or None,
        policy_kwargs={"policy_config": plan.policy_config.to_dict()},
        tensorboard_log=str(tb_dir),
        seed=seed,
        device="cpu",
        verbose=0,
        # From scratch the policy is random: a critic trained for it alone would be wasted steps.
        critic_warmup_steps=0 if cfg.from_scratch else cfg.critic_warmup.steps,
        critic_warmup_lr=cfg.critic_warmup.learning_rate,
        run_steps=p.run_steps,
    )
    if plan.source is not None:
        model.policy.load_state_dict(plan.source.policy.state_dict())
    if plan.dataset is not None:
        model.bc = _regulariser(plan, model.policy)
    if plan.constrained:
        from opfor.refinement.constraint import RetentionConstraint

        model.constraint = RetentionConstraint(
            plan.constrained, model.policy, cfg.constraint, p.n_steps, cfg.envs, p
        )
    return model


def _wrapper(plan: Plan) -> Callable | None:
    """The arena's wrappers: the shaping innermost, the rules' costs around it, the shield outside
    (costs see what is taken)."""
    costs = _costs_wrapper(plan, _shaping_wrapper(plan))
    if not plan.shield:
        return costs
    from opfor.refinement.shield import ShieldWrapper

    behavior, rules, arena = plan.behavior, plan.shield, plan.arena
    # A shielded rule that is constrained or penalised is charged for what the policy proposed.
    names = [r.name for r in _costed_rules(plan)]
    charged = [(k, names.index(r.name)) for k, r in enumerate(rules) if r.name in names]
    penalty = plan.config.retain.penalty
    return lambda env: ShieldWrapper(costs(env) if costs else env, behavior, rules, arena, charged, penalty)


def _shaping_wrapper(plan: Plan) -> Callable | None:
    """The potential-based shaping of the rewards PPO learns from, if asked for."""
    weight, gamma = plan.config.shaping.pending_shot, plan.config.ppo.gamma
    if weight <= 0:
        return None
    from opfor.refinement.shaping import PendingShotShaping

    return lambda env: PendingShotShaping(env, weight, gamma)


def _costs_wrapper(plan: Plan, inner: Callable | None) -> Callable | None:
    """The wrapper that reports the rules' costs (and takes the penalty off the reward), if any,
    around ``inner``'s."""
    cfg = plan.config
    if cfg.retain.penalty <= 0 and not plan.constrained:
        return inner
    from opfor.refinement.costs import RuleCosts

    rules = _costed_rules(plan)
    behavior, arena, penalty = plan.behavior, plan.arena, cfg.retain.penalty
    # The expected cost needs, at every decision, which actions would break which rule.
    price = cfg.constraint.expected_cost > 0 and bool(plan.constrained)
    if inner is None:
        return lambda env: RuleCosts(env, rules, behavior, penalty, arena, price)
    return lambda env: RuleCosts(inner(env), rules, behavior, penalty, arena, price)


def _costed_rules(plan: Plan) -> list:
    """The rules whose costs the arena reports: the constraint's, else the penalised ones."""
    if plan.constrained or plan.config.retain.penalty <= 0:
        return plan.constrained
    from opfor.refinement.costs import penalised_rules

    # The constraint's rules are the penalised ones, and the shielded ones beside them.
    rules = penalised_rules(plan.rules)
    if not rules:
        raise OpforError(
            "--retain-penalty charges for per-decision rules, but every --retain rule is per episode",
            hint="name a per-decision rule (one with when/expect) in --retain",
        )
    return rules


def _regulariser(plan: Plan, policy: OpforPolicy) -> BCRegulariser:
    from opfor.clone import WindowSource

    cfg, ds = plan.config, plan.dataset
    source = WindowSource(ds, plan.policy_config.frames, cfg.ppo.gamma)
    per_update = cfg.bc.batches or max(1, cfg.rollout_size // cfg.ppo.batch_size)
    rows = source.rows(ds.train_episodes)
    if cfg.bc.actions:
        rows = bc_rows(source, rows, cfg.bc.actions, cfg.bc.context)
        if len(rows) == 0:
            raise OpforError(
                f"{ds.path}: no training step of the dataset has the action(s) "
                f"{', '.join(cfg.bc.actions)} that 'bc.actions' restricts BC to",
                hint="name actions the recorded behavior takes, or leave bc.actions empty",
            )
    lr = ppo_learning_rate(cfg.ppo, plan.policy_config.kind)
    return BCRegulariser(policy, source, rows, cfg.bc, lr, per_update, cfg.seed)
