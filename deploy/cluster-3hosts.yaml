# pbrl launch deploy/cluster-3hosts.yaml, run from the head node (or any host that reaches it):
#   head    10.0.0.1  router, recorder, reward service, learner, evaluator
#   worker  10.0.0.2  four actors
#   laptop  10.0.0.3  a person's labeling page (open http://10.0.0.3:8000/ on the laptop)
# Every host needs this checkout at `workdir` with pbrl installed in `python`'s environment, and
# ssh from the launching host without a password prompt (BatchMode). The run is private by default:
# pbrl launch makes a run CA and a certificate per role in runs/<run>/certs, sends each host its own
# keys, and the router admits only those certificates and lets each role do only what it may
# (deploy/SECURITY.md). `insecure: true` runs over plain TCP without either.
run: ""
connect: tls/10.0.0.1:7447
config: deploy/run.yaml          # relative to each host's workdir
hosts:
  head:
    ssh: pbrl@10.0.0.1
    workdir: pbrl
    python: .venv/bin/python
    roles:
      - {role: router, args: [--listen, tls/0.0.0.0:7447]}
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
      # off loopback the page is HTTPS, with a certificate of the run CA naming 10.0.0.3; the token
      # the page asks for is in labeler-human.token (mode 0600) in the laptop's workdir
      - {role: labeler, id: labeler-human, args: [--teacher, human, --host, 0.0.0.0, --port, "8000"]}
