"""Command lines shared by the CLI tests."""


def tiny_train(scheme: str, out, *extra: str) -> list[str]:
    """``qmarl train`` arguments for a one-update, two-round run into ``out``."""
    return [
        "train",
        "--scheme",
        scheme,
        "--updates",
        "1",
        "--episode-rounds",
        "2",
        "--out",
        str(out),
        "--quiet",
        *extra,
    ]
