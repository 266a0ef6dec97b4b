//! Cross-process end-to-end tests live in `tests/tests/`; they drive the real binaries.
