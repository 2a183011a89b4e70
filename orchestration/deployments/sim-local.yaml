# Everything on one machine: Zenoh peers on loopback (multicast scouting is always off).
# A tiny in-process router on tcp/127.0.0.1:7447 is the rendezvous point; every peer also
# listens on an ephemeral loopback port so that gossip lets the peers mesh directly.
#   tether up orchestration/deployments/sim-local.yaml
#   tether up orchestration/deployments/sim-local.yaml --profile scripted
version: 1
name: sim-local
description: ALOHA MuJoCo sim + smoother + VLM encoder + action expert on one machine
hosts:
  local:
    address: 127.0.0.1
    zenoh:
      mode: peer
      connect: [tcp/127.0.0.1:7447]
      listen: [tcp/127.0.0.1:0]
services:
  router:
    kind: router
    host: local
    zenoh: { mode: router, listen: [tcp/127.0.0.1:7447], connect: [] }
    restart: { policy: always, max_restarts: 10, backoff_s: 0.5 }
  gateway:
    kind: gateway
    host: local
    args: [--embodiment, aloha, --robot-id, aloha0]
    depends_on: [router]
    restart: { policy: on-failure, max_restarts: 3, backoff_s: 1.0 }
  vlm_encoder:
    kind: vlm_encoder
    host: local
    args: [--model, tiny]
    depends_on: [router]
    ready: { liveliness: vlm_encoder, timeout_s: 180 }
  action_expert:
    kind: action_expert
    host: local
    args: [--model, tiny, --checkpoint, "${TETHER_CHECKPOINT:-runs/checkpoints/tiny}"]
    depends_on: [vlm_encoder]
    ready: { liveliness: action_expert, timeout_s: 180 }
  smoother:
    # Stopped first on shutdown (nothing depends on it): it decelerates the robot to a hold
    # while the gateway and the policy are still up.
    kind: smoother
    host: local
    args: [--robot-id, aloha0, --source, policy]
    depends_on: [gateway, action_expert]
    stop_timeout_s: 5
    restart: { policy: always, max_restarts: 5, backoff_s: 0.5 }
  scripted:
    kind: scripted
    host: local
    args: [--robot-id, aloha0]
    depends_on: [gateway]
    ready: started
    restart: { policy: "no" }
profiles:
  default:
    description: the policy loop (no scripted source)
    services: [router, gateway, vlm_encoder, action_expert, smoother]
  scripted:
    description: sim + smoother fed by the scripted chunk source (no GPU services)
    services: [router, gateway, smoother, scripted]
    overrides:
      smoother: { args: [--robot-id, aloha0, --source, scripted], depends_on: [gateway] }
