"""Name -> constructor registries, so that every model part is chosen by name in the config."""

from __future__ import annotations

from typing import Callable, Generic, TypeVar

from cam4docc.config import ConfigError

T = TypeVar("T", bound=Callable)


class Registry(Generic[T]):
    """A named set of constructors. ``REG.register("name")`` decorates one; ``REG.get("name")``
    returns it, or raises ConfigError (a ValueError) naming the known choices."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, T] = {}

    def register(self, name: str) -> Callable[[T], T]:
        def decorate(constructor: T) -> T:
            if name in self._entries:
                raise ValueError(f"{self.kind} {name!r} is registered twice")
            self._entries[name] = constructor
            return constructor

        return decorate

    def get(self, name: str) -> T:
        try:
            return self._entries[name]
        except KeyError:
            raise ConfigError(f"unknown {self.kind} {name!r} (choices: {', '.join(sorted(self._entries))})") from None

    def names(self) -> list[str]:
        return sorted(self._entries)


IMAGE_ENCODERS: Registry = Registry("image encoder")
DEPTH_NETS: Registry = Registry("depth net")
LIFTINGS: Registry = Registry("lifting")
VOXEL_ENCODERS: Registry = Registry("voxel encoder")
PREDICTORS: Registry = Registry("predictor")
DECODERS: Registry = Registry("decoder")
HEADS: Registry = Registry("head")  # (cfg, out_channels, role "occupancy" | "flow") -> module
MODELS: Registry = Registry("model")
LOSSES: Registry = Registry("loss")  # by model name; models without an entry use OCFNetLoss
