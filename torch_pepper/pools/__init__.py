"""Worker pools, knowing nothing of what they run: picklable units of work in spawned
processes (:class:`~torch_pepper.pools.process.ProcessPool`) or as Ray tasks
(:class:`~torch_pepper.pools.ray.RayPool`), and players kept alive in worker processes
(:class:`~torch_pepper.pools.players.PlayerPool`) or Ray actors
(:class:`~torch_pepper.pools.ray_players.RayPlayerPool`). Each module is imported on its own;
none imports torch_pepper's algorithms, envs or runner."""
