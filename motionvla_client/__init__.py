"""Evaluation clients for motionvla policies: LIBERO (OpenVLA protocol) and SimplerEnv Bridge (WidowX).

Why a separate top-level package: simulators often live in their own Python environment (SimplerEnv pins
``numpy<2``, robot stacks pin their own torch), so the client must run without jax, flax or transformers. It talks
to a ``motionvla serve`` server through the published ``openpi-client`` package, or calls an in-process policy
object; everything here imports only numpy, PIL and (lazily) the simulator and the websocket client. The one piece of
``motionvla_jax`` it uses is nothing: image preparation for the model (resize, centre crop) is the policy's job, so
the client only does what the *environment* needs (LIBERO's 180° flip, the JPEG round trip of RLDS images,
SimplerEnv's 128 px round trip) and maps the 7-D action to the robot's command.
"""
