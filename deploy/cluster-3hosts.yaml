# pbrl launch deploy/cluster-3hosts.yaml, run from the head node (or any host that reaches it):
#   head    10.0.0.1  router, recorder, reward service, learner, evaluator
#   worker  10.0.0.2  four actors
#   laptop  10.0.0.3  a person's labeling page (open http://10.0.0.3:8000/ on the laptop)
# Every host needs this checkout at `workdir` with pbrl installed in `python`'s environment, and
# ssh from the launching host without a password prompt (BatchMode). For a network you do not
# control, run zenoh over TLS: see deploy/TLS.md.
run: ""
connect: tcp/10.0.0.1:7447
config: deploy/run.yaml          # relative to each host's workdir
hosts:
  head:
    ssh: pbrl@10.0.0.1
    workdir: pbrl
    python: .venv/bin/python
    roles:
      - {role: router, args: [--listen, tcp/0.0.0.0:7447]}
      - {role: recorder, args: [--out, "runs/{run}/log.mcap"]}
      - {role: reward-service, args: [--state-dir, "runs/{run}/state"]}
      - {role: learner}
      - {role: evaluator}
  worker:
    ssh: pbrl@10.0.0.2
    workdir: pbrl
    python: .venv/bin/python
    roles:
      - {role: actor, id: actor-0, args: [--seed, "0"]}
      - {role: actor, id: actor-1, args: [--seed, "1"]}
      - {role: actor, id: actor-2, args: [--seed, "2"]}
      - {role: actor, id: actor-3, args: [--seed, "3"]}
  laptop:
    ssh: me@10.0.0.3
    workdir: pbrl
    python: .venv/bin/python
    roles:
      # binding off loopback prints a token (in runs/<run>/logs/labeler-human.log) the page asks for
      - {role: labeler, id: labeler-human, args: [--teacher, human, --host, 0.0.0.0, --port, "8000"]}
