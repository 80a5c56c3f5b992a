# pbrl launch deploy/cluster-1host.yaml: every role on this host, over loopback. Like
# `pbrl local`, but with the role list written out (edit it: more actors, two teachers, ...).
run: ""                          # "" = launch-<date>-<time>
connect: tls/127.0.0.1:7447   # per-role certificates and the ACL (deploy/SECURITY.md)
config: deploy/run.yaml
hosts:
  this-host:
    roles:
      - {role: router, args: [--listen, tls/127.0.0.1:7447]}
      - {role: recorder, args: [--out, "runs/{run}/log.mcap"]}
      - {role: reward-service, args: [--state-dir, "runs/{run}/state"]}
      - {role: learner}
      - {role: evaluator}
      - {role: labeler, id: labeler-oracle, args: [--teacher, oracle]}
      - {role: actor, id: actor-0, args: [--seed, "0"]}
      - {role: actor, id: actor-1, args: [--seed, "1"]}
