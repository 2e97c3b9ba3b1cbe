# The daemon on a box without systemd: start-stop-daemon with a pid file; _pinspect_action start or stop.
# Exit status 1 means there was nothing to do (already running, or not running).
- name: "{{ _pinspect_action | capitalize }} the daemon (start-stop-daemon)"
  ansible.builtin.command:
    argv: "{{ ['start-stop-daemon', '--' + _pinspect_action, '--pidfile', _pinspect_pidfile, '--exec', _pinspect_python]
              + (['--background', '--make-pidfile', '--chdir', pinspect_state_dir, '--output', pinspect_state_dir + '/pinspect.log',
                  '--', '-m', 'service.cli', 'run', '--config', _pinspect_config] if _pinspect_action == 'start'
                 else ['--retry', 'TERM/10/KILL/5', '--remove-pidfile']) }}"
  environment:
    PYTHONUNBUFFERED: "1"
    NUMBA_CACHE_DIR: "{{ _pinspect_numba_cache }}"
  register: _pinspect_ssd
  changed_when: _pinspect_ssd.rc == 0
  failed_when: _pinspect_ssd.rc not in [0, 1]

- name: Wait for its web port (/metrics)
  ansible.builtin.wait_for:
    host: "{{ _pinspect_metrics_url | urlsplit('hostname') }}"
    port: "{{ pinspect_web_port }}"
    timeout: 60
  when: _pinspect_action == 'start' and _pinspect_ssd.rc == 0
