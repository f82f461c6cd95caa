"""Untrusted models run in a sandbox process, never in the daemon.

A model is code for onnxruntime: a file of a few hundred bytes can ask for gigabytes or
loop for ever, and it can behave on whatever a validator shows it and turn on the
frames of a real camera. So the daemon keeps every model out of its own process:

- `client`: the daemon's side. A long-lived process per active model answers the
  autopilot's frames; `scoring`: a scoring job gets a process of its own, at a
  background priority (rolle.realtime.background_nice).
- `worker`: the process's entry point, which hardens it (dies with the daemon, its
  own memory limit, the kernel's first choice when memory runs short), then `serve`:
  validates the model and answers requests, with a CPU limit per frame.
- `protocol`: the requests and replies on the two pipes, and the shared buffer that
  carries the frames.

A process that is killed (too slow), crashes or runs out of memory is a model failure:
the car stops, the daemon lives, and the next activation starts a fresh process.
"""
