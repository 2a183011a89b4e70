# The `./tether demo` deployment: one machine, but split like a real robot + GPU server.
# Robot side (gateway, smoother, recorder) and GPU side (VLM encoder, action expert) each hang
# off their own Zenoh router; the routers are joined only through the user-space WiFi link
# emulator, so every request and chunk crosses the simulated link. Services are Zenoh clients
# and gossip is off, so nothing can connect around the link. Ports come from the environment
# (`tether demo` picks free ones).
#   tether up orchestration/deployments/demo.yaml
version: 1
name: demo
description: ALOHA sim + RTC smoother | simulated WiFi | VLM encoder + action expert
hosts:
  local:
    address: 127.0.0.1
    zenoh:
      mode: client
      connect: [tcp/127.0.0.1:${TETHER_DEMO_ROBOT_PORT:-7451}]
      gossip: false
services:
  router_gpu:
    kind: router
    host: local
    zenoh: { mode: router, listen: [tcp/127.0.0.1:${TETHER_DEMO_GPU_PORT:-7453}], connect: [] }
    # The launcher reaches the GPU side only through this router and the link: "started".
    ready: { started: true, delay_s: 0.5 }
    restart: { policy: always, max_restarts: 5, backoff_s: 0.5 }
  link:
    kind: link
    host: local
    args: [--listen, "127.0.0.1:${TETHER_DEMO_LINK_PORT:-7452}",
           --forward, "127.0.0.1:${TETHER_DEMO_GPU_PORT:-7453}",
           --profile, "${TETHER_DEMO_LINK:-wifi-good}",
           --report, "${TETHER_DEMO_OUT:-runs/demo}/link.json"]
    depends_on: [router_gpu]
    ready: { started: true, delay_s: 0.5 }
    restart: { policy: always, max_restarts: 5, backoff_s: 0.5 }
  router_robot:
    kind: router
    host: local
    zenoh:
      mode: router
      listen: [tcp/127.0.0.1:${TETHER_DEMO_ROBOT_PORT:-7451}]
      connect: [tcp/127.0.0.1:${TETHER_DEMO_LINK_PORT:-7452}]
    depends_on: [link]
    ready: { started: true, delay_s: 0.5 }
    restart: { policy: always, max_restarts: 5, backoff_s: 0.5 }
  vlm_encoder:
    kind: vlm_encoder
    host: local
    # One torch thread each, as `tether eval` runs them: on a 2-core host the two services at
    # two threads each (their default) oversubscribe the cores, and every chunk comes later.
    args: [--model, tiny, --checkpoint, "${TETHER_CHECKPOINT:-checkpoints/tiny}",
           --threads, "${TETHER_DEMO_TORCH_THREADS:-1}"]
    zenoh: { connect: [tcp/127.0.0.1:${TETHER_DEMO_GPU_PORT:-7453}] }
    depends_on: [router_gpu]
    ready: { liveliness: vlm_encoder, timeout_s: 180 }
    restart: { policy: on-failure, max_restarts: 3, backoff_s: 0.5 }
  action_expert:
    kind: action_expert
    host: local
    # --target-hold-chunks: tether_expert.target_hold (0 turns it off, for comparisons)
    args: [--model, tiny, --checkpoint, "${TETHER_CHECKPOINT:-checkpoints/tiny}",
           --vlm-model, tiny, --threads, "${TETHER_DEMO_TORCH_THREADS:-1}",
           --target-hold-chunks, "${TETHER_DEMO_TARGET_HOLD_CHUNKS:-3}"]
    zenoh: { connect: [tcp/127.0.0.1:${TETHER_DEMO_GPU_PORT:-7453}] }
    depends_on: [vlm_encoder]
    ready: { liveliness: action_expert, timeout_s: 180 }
    restart: { policy: on-failure, max_restarts: 3, backoff_s: 0.5 }
  gateway:
    kind: gateway
    host: local
    args: [--embodiment, "${TETHER_DEMO_EMBODIMENT:-aloha}", --robot-id, demo0]
    depends_on: [router_robot]
    restart: { policy: on-failure, max_restarts: 3, backoff_s: 1.0 }
  recorder:
    kind: recorder
    host: local
    args: [--robot-id, demo0, --out, "${TETHER_DEMO_OUT:-runs/demo}/demo.mcap"]
    depends_on: [gateway]
    ready: { started: true, delay_s: 1.0 }
    stop_timeout_s: 10
  smoother:
    # Stopped first on shutdown: it brings the robot to a hold while the rest is still up.
    kind: smoother
    host: local
    args: [--robot-id, demo0, --source, policy, --model, tiny,
           --method, "${TETHER_DEMO_METHOD:-rtc_identity}",
           # Empty: the smoother asks the gateway for the current episode's instruction.
           --instruction, "${TETHER_DEMO_INSTRUCTION:-}"]
    depends_on: [gateway, action_expert, recorder]
    stop_timeout_s: 5
    restart: { policy: always, max_restarts: 5, backoff_s: 0.5 }
