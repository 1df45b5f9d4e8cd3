"""Using a learned policy: :func:`~torch_pepper.playback.saved_policy.load_policy` (a saved
run's mean policy as a TorchRL actor of its env, also ``torch_pepper.load_policy``) and
:func:`~torch_pepper.playback.play.play_episodes` (played, or rendered, on its Gymnasium env)."""
