"""What runs a chunk policy at inference, for any method: its TensorDict stages, the choice among sampled
chunks, the executors (chunk by chunk, or a temporal ensemble), the action clip and the inference settings.
It imports no method; the methods in ``colaflow.policies`` build their chunk policies from it."""
