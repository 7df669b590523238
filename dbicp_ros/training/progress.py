"""Progress bars (tqdm on stderr), or a silent stand-in when disabled (--no-progress, or on
every training process but rank 0)."""
from __future__ import annotations


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, *args, **kwargs) -> None:
        pass

    def close(self) -> None:
        pass


def progress_bar(total: int, enabled: bool, description: str, unit: str = "it", initial: int = 0):
    """A tqdm bar of `total` items starting at `initial`, or a no-op object."""
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit=unit, desc=description, dynamic_ncols=True,
                leave=False)
