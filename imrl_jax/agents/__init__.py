"""The agents, as the paper describes them: the developmental period (`development`) and the task phase (the
continuing `protocol`, the `skills` read from a development snapshot, the `skill_agent` over them, the `flat`
baseline, and reference `baselines`). They never import `imrl_jax.runtime`, which runs them fast."""
