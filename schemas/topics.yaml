# Key-expression catalogue: every key tether uses, its message, rate and QoS.
# Read by Python (tether_schemas.topics) and Rust (tether_schemas::topics); a test checks that
# every `type` names a message of schemas/proto and every placeholder is one of `placeholders`.
#
# kind:        publish | queryable | liveliness
# reliability: reliable | best_effort
# congestion:  block | drop      (what a publisher does when the link is congested)
# priority:    real_time | interactive_high | interactive_low | data_high | data | data_low | background
# express:     true = send at once, no batching
version: 1
placeholders:
  robot: robot id, e.g. aloha0
  camera: camera name from the EmbodimentDescription, e.g. top
  model: policy / encoder model id, e.g. tiny
  service: service name from the deployment file
  id: instance id (session id)
keys:
  state:
    key: tether/{robot}/state
    kind: publish
    type: tether.v1.JointState
    rate_hz: 500
    reliability: best_effort
    congestion: drop
    priority: real_time
    express: true
    doc: measured joint state from the gateway
  command:
    key: tether/{robot}/command
    kind: publish
    type: tether.v1.JointCommand
    rate_hz: 500
    reliability: reliable
    congestion: drop
    priority: real_time
    express: true
    doc: smoother setpoints to the gateway (zero-order hold, clamped)
  camera:
    key: tether/{robot}/camera/{camera}
    kind: publish
    type: tether.v1.Image
    rate_hz: 30
    reliability: best_effort
    congestion: drop
    priority: data_high
    express: false
    doc: compressed camera frames
  describe:
    key: tether/{robot}/describe
    kind: queryable
    type: tether.v1.EmbodimentDescription
    reply_type: tether.v1.EmbodimentDescription
    rate_hz: 0
    reliability: reliable
    congestion: block
    priority: interactive_high
    express: false
    doc: the robot's description (query payload empty)
  status:
    key: tether/{robot}/status
    kind: publish
    type: tether.v1.SmootherStatus
    rate_hz: 10
    reliability: reliable
    congestion: drop
    priority: data
    express: false
    doc: smoother state, chunk, loop timing
  chunk:
    key: tether/{robot}/chunk
    kind: publish
    type: tether.v1.ActionChunk
    rate_hz: 0
    reliability: reliable
    congestion: block
    priority: interactive_high
    express: true
    doc: chunks the smoother accepted, re-published robot-side for recorders and viewers
  request:
    key: tether/{robot}/request
    kind: publish
    type: tether.v1.InferenceRequest
    rate_hz: 0
    reliability: best_effort
    congestion: drop
    priority: data_low
    express: false
    doc: copies of sent inference requests, for recorders (never on the WiFi hop)
  scripted_chunk:
    key: tether/{robot}/scripted_chunk
    kind: publish
    type: tether.v1.ActionChunk
    rate_hz: 0
    reliability: reliable
    congestion: block
    priority: interactive_high
    express: true
    doc: chunks pushed by a scripted chunk source (tests, demonstrations), not the policy
  episode_reset:
    key: tether/{robot}/episode/reset
    kind: queryable
    type: tether.v1.ResetRequest
    reply_type: tether.v1.EpisodeStatus
    rate_hz: 0
    reliability: reliable
    congestion: block
    priority: interactive_high
    express: false
    doc: reset the scene with a seed
  episode_status:
    key: tether/{robot}/episode/status
    kind: queryable
    type: tether.v1.ResetRequest
    reply_type: tether.v1.EpisodeStatus
    rate_hz: 0
    reliability: reliable
    congestion: block
    priority: interactive_high
    express: false
    doc: current task, seed and success predicate (query payload may be empty)
  episode_started:
    key: tether/{robot}/episode/started
    kind: publish
    type: tether.v1.EpisodeStatus
    rate_hz: 0
    reliability: reliable
    congestion: block
    priority: interactive_high
    express: true
    doc: the gateway reset the scene (a sim reset teleports the arm home); the smoother re-anchors at the measured state
  episode_changed:
    key: tether/{robot}/episode/changed
    kind: publish
    type: tether.v1.EpisodeStatus
    rate_hz: 0
    reliability: reliable
    congestion: block
    priority: interactive_high
    express: true
    doc: the episode's status whenever the gateway saw it change (a status query with another success than the last one published), and its final status just before a reset ends it; the recorder keeps what a driver acted on
  infer:
    key: tether/policy/{model}/infer
    kind: queryable
    type: tether.v1.InferenceRequest
    reply_type: tether.v1.ActionChunk
    rate_hz: 0
    reliability: reliable
    congestion: block
    priority: interactive_high
    express: true
    doc: the policy's front door (reply ActionChunk, or Error)
  encode:
    key: tether/vlm/{model}/encode
    kind: queryable
    type: tether.v1.VlmEncodeRequest
    reply_type: tether.v1.VlmFeatures
    rate_hz: 0
    reliability: reliable
    congestion: block
    priority: interactive_high
    express: true
    doc: VLM backbone features (reply VlmFeatures, or Error)
  alive:
    key: tether/alive/{service}/{id}
    kind: liveliness
    type: ""
    rate_hz: 0
    reliability: reliable
    congestion: block
    priority: data
    express: false
    doc: liveliness token of a ready service
