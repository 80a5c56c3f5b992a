"""The ``labeler:`` section of a run's config and the teachers a labeler can be: light (no
gymnasium), so a supervisor can check a run's settings without loading the labeler."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from pathlib import Path

from pbrl.config import ConfigError

SCRIPTED = ("oracle", "stochastic", "myopic", "mistake", "skip", "equal")
TEACHERS = (*SCRIPTED, "human")
LABEL_REWARDS = ("env", "failure")
MAX_INSTRUCTIONS = 2000


@dataclass
class LabelerConfig:
    """The ``labeler:`` section of a run's YAML config (``--set KEY=VALUE`` overrides a key)."""

    teacher: str = "oracle"       # one of TEACHERS
    seed: int = 0
    beta: float = 1.0             # stochastic: sigmoid slope, per unit of return
    gamma: float = 0.9            # myopic: discount towards the past
    epsilon: float = 0.1          # mistake: probability of swapping LEFT and RIGHT
    skip_threshold: float | None = None   # skip: decline when both returns are below it
    equal_threshold: float | None = None  # equal: EQUAL when the returns differ by less
    label_reward: str = "env"     # "env": the env reward; "failure": step_reward/failure_reward
    step_reward: float = 0.0
    failure_reward: float = -1.0
    lease_s: float = 30.0         # how long the service holds a pulled query for this labeler
    poll_s: float = 0.2           # pause before asking again when no query is pending
    query_timeout_s: float = 5.0
    ack_timeout_s: float = 5.0    # how long to wait for the service's LabelAck
    max_labels: int = 0           # stop after this many accepted labels (0: run until stopped)
    # human web page
    instructions: str = ""        # the task, shown to annotators above the clips (plain text)
    host: str = "127.0.0.1"
    port: int = 8000
    token: str = ""               # required from every page request when set; generated for non-loopback binds
    token_file: str = ""          # where the token is written, mode 0600 (default ./<labeler id>.token)
    tls_cert: str = ""            # the page's HTTPS certificate (PEM); default off loopback: the
    tls_key: str = ""             # labeler's own one in the bus's certs folder, if it names --host
    insecure_http: bool = False   # allow plain HTTP off loopback when no certificate is usable
    width: int = 240
    height: int = 240
    shadows: bool = False         # software GL renders shadows ~8x slower
    reflections: bool = False
    jpeg_quality: int = 80
    prefetch: int = 1             # queries rendered ahead for each annotator
    human_lease_s: float = 600.0  # lease for each query an annotator holds (shown or prefetched)
    idle_s: float = 900.0         # an annotator whose page has not been heard from for this long is dropped

    def __post_init__(self):
        def bad(key: str, problem: str) -> ConfigError:
            return ConfigError(f"labeler.{key} {problem}")

        if self.teacher not in TEACHERS:
            raise bad("teacher", f"{self.teacher!r} is not one of {', '.join(TEACHERS)}")
        if self.label_reward not in LABEL_REWARDS:
            raise bad("label_reward", f"{self.label_reward!r} is not one of {', '.join(LABEL_REWARDS)}")
        if not self.beta > 0:
            raise bad("beta", f"must be > 0 (a larger β is a more rational teacher), not {self.beta}")
        if not 0 < self.gamma <= 1:
            raise bad("gamma", f"must be in (0, 1], not {self.gamma}")
        if not 0 <= self.epsilon <= 1:
            raise bad("epsilon", f"must be a probability in [0, 1], not {self.epsilon}")
        for key in ("skip_threshold", "equal_threshold"):
            value = getattr(self, key)
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
                raise bad(key, f"must be a number (a segment return), not {value!r}")
        if self.teacher == "skip" and self.skip_threshold is None:
            raise bad("skip_threshold", "must be set for the skip teacher: a segment return, e.g. "
                      "ε × average episode return × H / episode length (BPref)")
        if self.teacher == "equal" and not (self.equal_threshold or 0) > 0:
            raise bad("equal_threshold", "must be set > 0 for the equal teacher: a segment return, "
                      "e.g. ε × average episode return × H / episode length (BPref)")
        for key in ("lease_s", "poll_s", "query_timeout_s", "ack_timeout_s", "human_lease_s", "idle_s"):
            if not getattr(self, key) > 0:
                raise bad(key, f"must be > 0 seconds, not {getattr(self, key)}")
        if self.max_labels < 0 or self.prefetch < 0:
            raise bad("max_labels" if self.max_labels < 0 else "prefetch", "must be >= 0")
        if not (16 <= self.width <= 1920 and 16 <= self.height <= 1920):
            raise bad("width", f"and height must be 16..1920 pixels, not {self.width}x{self.height}")
        if not 1 <= self.jpeg_quality <= 95:
            raise bad("jpeg_quality", f"must be 1..95, not {self.jpeg_quality}")
        if not 0 <= self.port <= 65535:
            raise bad("port", f"must be 0..65535 (0: any free port), not {self.port}")
        if bool(self.tls_cert) != bool(self.tls_key):
            raise bad("tls_cert" if self.tls_key else "tls_key",
                      "must be given with labeler.tls_key / tls_cert: the page's certificate and "
                      "its private key (--tls-cert FILE --tls-key FILE)")
        if not isinstance(self.insecure_http, bool):
            raise bad("insecure_http", f"must be true or false, not {self.insecure_http!r}")
        if len(self.instructions) > MAX_INSTRUCTIONS:
            raise bad("instructions", f"has {len(self.instructions)} characters: at most "
                      f"{MAX_INSTRUCTIONS} (a sentence or two that says what makes a clip better)")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def uses_tls(section: dict) -> bool:
    """Whether a page with this ``labeler:`` section is served over HTTPS: with a certificate
    given, or off loopback unless plain HTTP is allowed (labeler.web refuses to start where no
    certificate is usable and ``insecure_http`` is not set)."""
    if section.get("tls_cert"):
        return True
    return not is_loopback(section["host"]) and not section.get("insecure_http")


def default_token_file(labeler_id: str) -> str:
    return f"{labeler_id}.token"


def page_url(host: str, port: int, tls: bool = False) -> str:
    """The address to open the page at when it is bound to ``host``:``port`` (a wildcard bind is
    opened via loopback); ``tls``: served over HTTPS."""
    shown = {"0.0.0.0": "127.0.0.1", "::": "::1", "": "127.0.0.1"}.get(host, host)
    scheme = "https" if tls else "http"
    return f"{scheme}://[{shown}]:{port}/" if ":" in shown else f"{scheme}://{shown}:{port}/"


def page_notice(section: dict, labeler_id: str, log: Path) -> str:
    """The line a supervisor prints for a human labeler it starts with this ``labeler:`` section,
    whose output goes to ``log``."""
    host, port, token = section["host"], section["port"], section["token"]
    if not port:
        return f"labeling page ({labeler_id}): on a free port; its URL is printed in {log}"
    line = f"labeling page ({labeler_id}): {page_url(host, port, uses_tls(section))}"
    if token or not is_loopback(host):
        token_file = section.get("token_file") or default_token_file(labeler_id)
        line += f" (the page asks for the token in {token_file}; see {log})"
    return line
