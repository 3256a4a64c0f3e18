"""Signed model messages in, verified models out — for every service that runs the model.

Inference serves the model; the calibrator runs it over its own HF-withheld denials. Both
must take exactly the same weights by exactly the same rule, so the rule lives here once:
an Ed25519 signature by one of ``security.trusted_keys`` (:mod:`mfrpinp.core.signing`),
:class:`ModelGate`'s version rule, then the numpy forward built from the named arrays
(hash, config fingerprint, architecture, finite values; :func:`forward_from_weights`). A
refusal is counted (``weights_unsigned``, ``_bad_signature``, ``_untrusted_key``,
``_bad_hash``, ``_stale``, ``_rejected``, and the same with ``quantile_``) and logged
rate-limited; what is in use stays. The message in use arriving again (a holder asked after a
reconnect that has not published since) is counted as ``_in_use``, not as stale.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from mfrpinp.bus.bus import RateLimitedLog
from mfrpinp.config import Config
from mfrpinp.core.predictors import mfrpinp_predictor
from mfrpinp.core.signing import ModelGate, TrustedKeys, Verdict
from mfrpinp.io.keys import load_trusted_keys
from mfrpinp.io.weights import CheckpointError, forward_from_weights
from mfrpinp.schemas import Quantile, Weights

log = logging.getLogger(__name__)


def trusted_keys(cfg: Config) -> TrustedKeys:
    """``security.trusted_keys``, read before a service starts.

    Raises:
        KeyFileError: a key file is unreadable or malformed (the service refuses to start).
    """
    return load_trusted_keys(cfg.security.trusted_keys)


class TrustedModels:
    """Verifies weights and quantiles for one service against ``keys``
    (:func:`trusted_keys`); ``inc(name)`` counts a refusal or an acceptance."""

    def __init__(
        self, cfg: Config, keys: TrustedKeys, inc: Callable[[str], Any], service: str
    ) -> None:
        self.cfg, self.keys, self._inc = cfg, keys, inc
        self.required = cfg.security.require_signatures
        self.weights_gate, self.quantile_gate = ModelGate(), ModelGate()
        self._rlog = RateLimitedLog(log)
        if self.required and not len(self.keys):
            log.warning(
                "%s: security.trusted_keys is empty and security.require_signatures is true: "
                "every weights and quantile message will be refused", service,
            )  # fmt: skip
        elif not self.required:
            log.warning(
                "%s: security.require_signatures is false: unsigned weights and quantiles are "
                "accepted; anyone who can publish on the bus can replace the model", service,
            )  # fmt: skip

    def trusted(self, m: Weights | Quantile, kind: str) -> bool:
        """The signature check; a refusal is counted and logged (rate-limited)."""
        verdict = self.keys.verify(m)
        if verdict is Verdict.OK or (verdict is Verdict.UNSIGNED and not self.required):
            return True
        self._inc(f"{kind}_{verdict.value}")
        who = f"key {m.sig.key_id} run {m.sig.run_id}" if m.sig is not None else "no signature"
        self._rlog.warning(
            f"{kind}:{verdict.value}",
            "refused %s v%d (%s): %s; keeping the one in use", kind, m.version, who,
            verdict.value,
        )  # fmt: skip
        return False

    def _admissible(self, m: Weights | Quantile, kind: str, gate: ModelGate) -> bool:
        """The rule weights and quantiles share, in its order: the signature check, then the
        gate's — the message in use arriving again (asked after a reconnect: nothing new) is
        counted ``<kind>_in_use``, one the gate would not take ``<kind>_stale``. True: the
        message may replace the one in use (the gate is not moved here)."""
        if not self.trusted(m, kind):
            return False
        if gate.is_current(m):
            self._inc(f"{kind}_in_use")
            return False
        if not gate.is_newer(m):
            self._inc(f"{kind}_stale")
            return False
        return True

    def weights(self, m: Weights) -> tuple[Any, Any] | None:
        """``(forward, predict)`` for a weights message that passes every check (the gate
        then moves to it), else None. The forward is built here, outside any estimator step."""
        if not self._admissible(m, "weights", self.weights_gate):
            return None
        try:
            model = forward_from_weights(m, self.cfg)
        except CheckpointError as exc:
            self._inc("weights_rejected")
            self._rlog.warning("weights:rejected", "rejected weights v%d: %s", m.version, exc)
            return None
        self.weights_gate.accept(m)
        self._inc("weights_accepted")
        return model, mfrpinp_predictor(model)

    def quantile(self, m: Quantile) -> bool:
        """True for a quantile that passes the signature check and the version rule (the gate
        then moves to it)."""
        if not self._admissible(m, "quantile", self.quantile_gate):
            return False
        self.quantile_gate.accept(m)
        self._inc("quantile_accepted")
        return True
