"""Playing a search's parameters on environments: one pass of an env's rows
(:mod:`~torch_pepper.rollouts.passes`, with Gymnasium's vector env stepped directly in
:mod:`~torch_pepper.rollouts.gym_steps`), a search's rollouts as passes here or on a pool
(:class:`~torch_pepper.rollouts.env_episodes.EnvEpisodes`), the envs of a ``make_env`` set up
once (:class:`~torch_pepper.rollouts.setup.EnvSetup`), NAO's episodes in worker processes
(:mod:`~torch_pepper.rollouts.nao`) and a collector's batch split into episodes
(:func:`~torch_pepper.rollouts.episode_split.split_episodes`)."""
