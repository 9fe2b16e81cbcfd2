"""`motionvla eval`: closed-loop benchmark runs of a checkpoint or a policy server.

The benchmark clients live in the top-level ``motionvla_client`` package (no jax, so they also run in a simulator's
own Python); this room only wires them to the command line and, for ``--checkpoint``, to the in-process policy.
"""
