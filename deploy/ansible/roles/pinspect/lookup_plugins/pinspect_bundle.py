"""lookup('pinspect_bundle', FILE): a bundle's part id and version from its manifest, on the controller.

Only for choosing the boxes whose recipes use that part; the box verifies the bundle (checksums,
signature against its trusted keys) when ``pinspect bundle install`` takes it.
"""

from __future__ import annotations

import zipfile

import yaml
from ansible.errors import AnsibleLookupError
from ansible.plugins.lookup import LookupBase


class LookupModule(LookupBase):
    def run(self, terms, variables=None, **kwargs):
        out = []
        for path in terms:
            try:
                with zipfile.ZipFile(path) as z:
                    part = yaml.safe_load(z.read("manifest.yaml"))["part"]
                out.append({"part": str(part["id"]), "version": int(part["version"])})
            except (OSError, KeyError, TypeError, ValueError, zipfile.BadZipFile, yaml.YAMLError) as e:
                raise AnsibleLookupError(f"pinspect_bundle: {path}: not a pinspect bundle ({e})") from e
        return out
