"""What a converter provides, and the errors it raises.

A converter is one module ``converters/<dataset>.py`` with a ``Converter`` subclass and a
``main()`` that calls ``converters.driver.main(TheConverter)``. It only knows its dataset's native
layout: the driver does discovery filtering, parallelism, resume, packing and failure reports.

    @dataclass
    class MyConfig(ConverterConfig):
        depth_scale_m: float = 0.01
        \"\"\"metres per raw depth unit (the PNGs store centimetres).\"\"\"

    class MyConverter(Converter):
        name = "mydataset"; license = "CC BY 4.0"; is_metric = True
        config_class = MyConfig
        def list_scenes(self): ...        # -> list[SceneRef], sorted, any split labels
        def read_scene(self, scene): ...  # -> iterator of datasets.format.Frame

Bad input: raise ``ConversionError(path, reason)`` (or let an exception escape inside
``self.reading(path)``); the driver records the scene as failed with that file and reason and
carries on with the other scenes.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from typing import Iterator

from datasets import io
from datasets.format import Frame, SceneRef


class ConversionError(Exception):
    """A raw file is missing, unreadable, corrupt or inconsistent. ``file`` is relative to the root."""

    def __init__(self, file: str | None, reason: str):
        self.file = file
        self.reason = reason
        super().__init__(f"{file}: {reason}" if file else reason)


@dataclass
class ConverterConfig:
    """Options every converter has. Subclasses add dataset fields with units in name and docstring."""

    root: str = ""
    """Folder of the raw dataset exactly as distributed (unzipped)."""


class Converter:
    name: str = ""
    """Dataset name; also the output folder ``<out>/<name>/`` and the shard prefix."""
    license: str = ""
    is_metric: bool = False
    """True when depth and translations are metres."""
    is_synthetic: bool = False
    version: str = "1"
    """Bump when the output of this converter changes for the same input."""
    config_class: type = ConverterConfig

    def __init__(self, config: ConverterConfig):
        self.config = config
        self.root = config.root

    # ------------------------------------------------------------ to implement
    def list_scenes(self) -> list[SceneRef]:
        raise NotImplementedError

    def read_scene(self, scene: SceneRef) -> Iterator[Frame]:
        raise NotImplementedError

    # ------------------------------------------------------------ helpers
    def path(self, *parts: str) -> str:
        return os.path.join(self.root, *parts)

    def rel(self, path: str) -> str:
        return os.path.relpath(path, self.root)

    @contextlib.contextmanager
    def reading(self, path: str):
        """Turn any error raised while reading ``path`` into a ConversionError naming it."""
        if not os.path.exists(path):
            raise ConversionError(self.rel(path), "missing file")
        try:
            yield path
        except ConversionError:
            raise
        except Exception as exc:
            raise ConversionError(self.rel(path), f"{type(exc).__name__}: {exc}") from exc

    def read_image_bytes(self, path: str) -> tuple[bytes, int, int]:
        """(encoded bytes, width, height) of a JPEG/PNG, for passing through untouched.

        The size comes from the header; a missing, truncated or non-image file raises a
        ConversionError naming it.
        """
        with self.reading(path):
            with open(path, "rb") as f:
                data = f.read()
            width, height = io.image_size(data)
        return data, width, height

    def require(self, path: str) -> str:
        if not os.path.exists(path):
            raise ConversionError(self.rel(path), "missing file")
        return path
