"""`motionvla serve --checkpoint DIR --port P`: a checkpoint behind the openpi websocket protocol.

Imports nothing heavy at module level (jax and the model load only when the command runs).
"""

from __future__ import annotations


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "serve", help="serve a checkpoint over the openpi websocket protocol (openpi-client talks to it)",
        description="Serve a trained checkpoint as a policy: websocket + msgpack (openpi's msgpack_numpy), a "
                    "metadata frame on connect, GET /healthz. See docs/policy.md.")
    parser.add_argument("--checkpoint", required=True,
                        help="training workdir (latest step) or a step directory WORKDIR/checkpoints/STEP")
    parser.add_argument("--port", type=int, default=8000, help="TCP port (default 8000; 0 = any free port)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="interface to listen on (default 127.0.0.1; 0.0.0.0 serves other machines)")
    parser.add_argument("--unnorm-key", default=None,
                        help="dataset whose statistics de-normalize actions (required when the checkpoint holds "
                             "several)")
    parser.add_argument("--step", type=int, default=None, help="checkpoint step of a workdir (default: latest)")
    parser.add_argument("--temperature", type=float, default=0.0, help="0 = greedy (default); > 0 samples")
    parser.add_argument("--seed", type=int, default=0, help="sampling seed (with --temperature > 0)")
    parser.add_argument("--max-message-mb", type=float, default=32.0,
                        help="requests larger than this get an error reply (default 32)")
    parser.add_argument("--max-batch", type=int, default=1,
                        help="run up to this many waiting requests as one batch (default 1)")
    parser.add_argument("--keepalive-s", type=float, default=None,
                        help="ping clients every S seconds and drop one silent for S more (default: no pings, so a "
                             "client busy in its simulator is never dropped)")
    parser.set_defaults(func=_serve)


def warm_up(policy, batch: int):
    """One call at the batch size the server will use, with every input the checkpoint takes (a wrist image, a
    state): the program clients will run is compiled before the first one arrives."""
    import numpy as np

    blank = np.zeros((policy.image_size, policy.image_size, 3), np.uint8)
    extra = {}
    if policy.wrist_camera:
        extra["wrist_images"] = [blank] * batch
    if policy.state_dim:
        extra["states"] = [np.zeros(policy.state_dim, np.float32)] * batch
    return policy.infer_batch([blank] * batch, ["pick up the object"] * batch, **extra)


def start_server(args):
    """Loads the checkpoint, compiles the step, starts serving in a background thread; returns the server."""
    import logging

    from motionvla_jax.policy.policy import Policy
    from motionvla_jax.policy.server import PolicyServer, ServerConfig, check_address

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    config = ServerConfig(host=args.host, port=args.port, max_message_mb=args.max_message_mb,
                          max_batch=args.max_batch, keepalive_s=getattr(args, "keepalive_s", None))
    check_address(config.host, config.port)  # a bad --host/--port is one line now, not after the checkpoint loads
    policy = Policy.from_checkpoint(args.checkpoint, unnorm_key=args.unnorm_key, step=args.step,
                                    temperature=args.temperature, seed=args.seed)
    server = PolicyServer(policy, config)
    warm_up(policy, args.max_batch)  # compile before the first client arrives
    server.start()
    print(f"motionvla serve: {policy.checkpoint} (stage {policy.stage}, unnorm_key {policy.unnorm_key}) on "
          f"ws://{args.host}:{server.port}", flush=True)
    return server


def _serve(args) -> int:
    server = start_server(args)
    try:
        server.wait()
    except KeyboardInterrupt:
        server.stop()
    return 0
