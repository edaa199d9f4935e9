"""Configs as plain data: the one helper the components share with the config module, kept in a leaf module
(it imports only omegaconf) so that nothing that :mod:`forsim.config` reads imports it back."""

from __future__ import annotations

from omegaconf import OmegaConf


def to_plain(cfg) -> dict:
    """A (nested) mapping or OmegaConf config as a plain, resolved dict."""
    return OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else dict(cfg)
