"""The part bundle: the declared contract both halves share (``contract``), the verified archive (``archive``)
and the device's versioned store (``store``)."""
