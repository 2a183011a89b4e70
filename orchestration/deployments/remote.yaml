# Robot host (gateway + smoother) and GPU host (router + vlm_encoder + action_expert).
# Every link between hosts is TLS with mutual authentication (a CA-signed certificate is
# required to connect), every session also authenticates with user/password, and the router
# enforces access control: only the robot host's identity may put on tether/<robot>/command,
# only the robot and GPU identities may query tether/policy/**.
#   tether certs --out runs/certs                       # development CA + certificates
#   tether up orchestration/deployments/remote.yaml --host gpu     (on the GPU server)
#   tether up orchestration/deployments/remote.yaml --host robot   (on the robot)
# Addresses and the certificate directory come from the environment (defaults: loopback).
version: 1
name: remote
description: robot host + GPU host over a TLS Zenoh router with access control
hosts:
  robot:
    address: "${TETHER_ROBOT_ADDR:-127.0.0.1}"
    zenoh:
      mode: client
      connect: ["tls/${TETHER_GPU_ADDR:-127.0.0.1}:${TETHER_ROUTER_PORT:-7447}"]
      tls:
        root_ca: "${TETHER_CERTS:-../../runs/certs}/ca.pem"
        cert: "${TETHER_CERTS:-../../runs/certs}/robot.pem"
        key: "${TETHER_CERTS:-../../runs/certs}/robot.key"
      auth:
        user: robot-aloha0
        password_file: "${TETHER_CERTS:-../../runs/certs}/robot.password"
  gpu:
    address: "${TETHER_GPU_ADDR:-127.0.0.1}"
    zenoh:
      mode: client
      connect: ["tls/${TETHER_GPU_ADDR:-127.0.0.1}:${TETHER_ROUTER_PORT:-7447}"]
      tls:
        root_ca: "${TETHER_CERTS:-../../runs/certs}/ca.pem"
        cert: "${TETHER_CERTS:-../../runs/certs}/gpu.pem"
        key: "${TETHER_CERTS:-../../runs/certs}/gpu.key"
      auth:
        user: gpu
        password_file: "${TETHER_CERTS:-../../runs/certs}/gpu.password"
services:
  router:
    kind: router
    host: gpu
    zenoh:
      mode: router
      listen: ["tls/${TETHER_GPU_ADDR:-127.0.0.1}:${TETHER_ROUTER_PORT:-7447}"]
      connect: []
      tls:
        root_ca: "${TETHER_CERTS:-../../runs/certs}/ca.pem"
        cert: "${TETHER_CERTS:-../../runs/certs}/router.pem"
        key: "${TETHER_CERTS:-../../runs/certs}/router.key"
        mtls: true
      auth:
        dictionary_file: "${TETHER_CERTS:-../../runs/certs}/users.txt"
      access_control:
        enabled: true
        default_permission: deny
        rules:
          - id: command-put
            messages: [put]
            flows: [ingress]
            key_exprs: ["tether/aloha0/command"]
            permission: allow
          - id: robot-publish
            messages: [put, delete, declare_queryable, reply, liveliness_token]
            flows: [ingress]
            key_exprs: ["tether/aloha0/**", "tether/alive/**"]
            permission: allow
          - id: policy-query
            messages: [query]
            flows: [ingress]
            key_exprs: ["tether/policy/**"]
            permission: allow
          - id: gpu-serve
            messages: [declare_queryable, reply, liveliness_token, query, put]
            flows: [ingress]
            key_exprs: ["tether/policy/**", "tether/vlm/**", "tether/alive/**"]
            permission: allow
          - id: describe-query
            messages: [query]
            flows: [ingress]
            key_exprs: ["tether/*/describe", "tether/vlm/**"]
            permission: allow
          - id: subscribe-and-deliver
            # Declarations and deliveries towards authenticated sessions; puts themselves are
            # gated at ingress above.
            messages: [declare_subscriber, declare_liveliness_subscriber, liveliness_query]
            flows: [ingress]
            key_exprs: ["tether/**"]
            permission: allow
          - id: egress-all
            messages: [put, delete, query, reply, declare_subscriber, declare_queryable,
                       liveliness_token, declare_liveliness_subscriber, liveliness_query]
            flows: [egress]
            key_exprs: ["tether/**"]
            permission: allow
        subjects:
          - id: robot
            cert_common_names: [robot-aloha0]
            usernames: [robot-aloha0]
          - id: gpu
            cert_common_names: [gpu]
            usernames: [gpu]
        policies:
          - id: robot-host
            subjects: [robot]
            rules: [command-put, robot-publish, policy-query, describe-query,
                    subscribe-and-deliver, egress-all]
          - id: gpu-host
            subjects: [gpu]
            rules: [gpu-serve, describe-query, subscribe-and-deliver, egress-all]
    restart: { policy: always, max_restarts: 10, backoff_s: 0.5 }
  vlm_encoder:
    kind: vlm_encoder
    host: gpu
    args: [--model, tiny]
    depends_on: [router]
    ready: { liveliness: vlm_encoder, timeout_s: 180 }
  action_expert:
    kind: action_expert
    host: gpu
    args: [--model, tiny, --checkpoint, "${TETHER_CHECKPOINT:-runs/checkpoints/tiny}"]
    depends_on: [vlm_encoder]
    ready: { liveliness: action_expert, timeout_s: 180 }
  gateway:
    kind: gateway
    host: robot
    args: [--embodiment, aloha, --robot-id, aloha0]
    restart: { policy: on-failure, max_restarts: 3 }
  smoother:
    # The robot side keeps running when the WiFi hop or the GPU host goes away: the smoother
    # decelerates and holds until chunks come back. depends_on action_expert is on another
    # host, so it only orders a single-host launch; across hosts it is not waited for.
    kind: smoother
    host: robot
    args: [--robot-id, aloha0, --source, policy]
    depends_on: [gateway, action_expert]
    restart: { policy: always, max_restarts: 10, backoff_s: 0.5 }
profiles:
  default:
    description: the whole system (each host starts its own part with --host)
