"""The failure type of the classic pipeline."""


class ClassicFailure(RuntimeError):
    """Raised when the classic pipeline cannot give a trustworthy result (too few matches or inliers, no motion).

    Attributes:
        reason: short machine-readable cause (``"matches"``, ``"inliers"``, ``"cheirality"``, ``"refinement"``,
            ``"rotation"``: translation unobservable, a pure rotation explains the matches).
        info: the diagnostics gathered up to the failure (numbers of matches, inliers, ...).
    """

    def __init__(self, message: str, reason: str, info: dict | None = None):
        super().__init__(message)
        self.reason = reason
        self.info = dict(info or {})
