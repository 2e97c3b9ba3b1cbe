galaxy_info:
  role_name: pinspect
  author: pinspect
  description: install pinspect on a cell's edge box from the offline wheelhouse, template its config, roll out bundles
  license: LicenseRef-Proprietary
  min_ansible_version: "2.19"
  platforms:
    - name: Debian
      versions: [bookworm]
dependencies: []
