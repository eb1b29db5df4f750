"""Configs, launching, and the ``gcrl`` command line."""
