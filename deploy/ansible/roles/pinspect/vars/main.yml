# Where things lie on the box (under pinspect_destdir on a staging root); install.sh's layout.
_pinspect_venv: "{{ pinspect_destdir }}{{ pinspect_prefix }}/venv"
_pinspect_python: "{{ _pinspect_venv }}/bin/python"     # the venv's own python: its scripts name the box's PREFIX
_pinspect_cli: ["{{ _pinspect_python }}", -m, service.cli]
_pinspect_config: "{{ pinspect_destdir }}/etc/pinspect/pinspect.yaml"
_pinspect_kit: "{{ pinspect_destdir }}{{ pinspect_prefix }}/kit"        # install.sh and the files it installs
_pinspect_wheelhouse: "{{ pinspect_destdir }}{{ pinspect_prefix }}/wheelhouse"
_pinspect_marker: "{{ _pinspect_venv }}/.installed-by-ansible"         # what the venv was installed from
_pinspect_ip_filter: "{{ pinspect_destdir }}/etc/systemd/system/pinspect.service.d/50-ip-filter.conf"
_pinspect_pidfile: "{{ pinspect_state_dir }}/pinspect.pid"                # start-stop-daemon only
_pinspect_numba_cache: "{{ pinspect_destdir }}/var/cache/pinspect/numba"  # the unit's NUMBA_CACHE_DIR
_pinspect_systemd: "{{ pinspect_service_manager == 'systemd' }}"
_pinspect_metrics_url: "http://{{ '127.0.0.1' if pinspect_web_host == '0.0.0.0' else pinspect_web_host }}:{{ pinspect_web_port }}/metrics"
