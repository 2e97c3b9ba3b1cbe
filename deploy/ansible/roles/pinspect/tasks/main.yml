# Install or upgrade pinspect on the box from the offline wheelhouse, template its config from the
# inventory (validated on the box first), write the unit's IP filter, and (re)start the daemon when any
# of it changed. Idempotent: a second run reports no changes.
- name: Check the service manager
  ansible.builtin.assert:
    that: pinspect_service_manager in ['systemd', 'start-stop-daemon']
    fail_msg: "pinspect_service_manager must be systemd or start-stop-daemon, got {{ pinspect_service_manager }}"
    quiet: true

- name: Find the pinspect wheel in the wheelhouse for the box's CPU
  ansible.builtin.find:
    paths: "{{ pinspect_wheelhouses }}/{{ ansible_facts.architecture }}"
    patterns: pinspect-*.whl
  delegate_to: localhost
  register: _pinspect_wheel

- name: Check there is exactly one
  ansible.builtin.assert:
    that: _pinspect_wheel.files | length == 1
    fail_msg: >-
      {{ pinspect_wheelhouses }}/{{ ansible_facts.architecture }} needs exactly one pinspect-*.whl
      (deploy/wheelhouse.sh -o {{ pinspect_wheelhouses }}/{{ ansible_facts.architecture }} --arch {{ ansible_facts.architecture }})
    quiet: true

- name: Checksum the wheel
  ansible.builtin.stat:
    path: "{{ _pinspect_wheel.files[0].path }}"
    checksum_algorithm: sha256
  delegate_to: localhost
  register: _pinspect_wheel_stat

- name: Make the kit and wheelhouse folders
  ansible.builtin.file:
    path: "{{ item }}"
    state: directory
    mode: "0755"
  loop: ["{{ _pinspect_kit }}", "{{ _pinspect_wheelhouse }}"]

- name: Copy the installer kit (deploy/install.sh and the files it installs)
  ansible.builtin.copy:
    src: "{{ role_path }}/../../../{{ item }}"
    dest: "{{ _pinspect_kit }}/{{ item }}"
    mode: "{{ '0755' if item.endswith(('.sh', '.py')) else '0644' }}"
  loop: [install.sh, ip_filter.py, pinspect.service, 60-pinspect-oak.rules, pinspect.example.yaml]
  register: _pinspect_kit_copy

- name: Read what the venv was installed from
  ansible.builtin.slurp:
    src: "{{ _pinspect_marker }}"
  register: _pinspect_installed
  failed_when: false

- name: Say what it must be installed from
  ansible.builtin.set_fact:
    _pinspect_want: >-
      {{ _pinspect_wheel.files[0].path | basename }} sha256:{{ _pinspect_wheel_stat.stat.checksum }}
      extras={{ pinspect_extras }} journald={{ pinspect_journald | bool }} prefix={{ pinspect_prefix }}

- name: Does the venv need installing (a new wheel, extras or kit)?
  ansible.builtin.set_fact:
    _pinspect_install: "{{ _pinspect_kit_copy.changed or (_pinspect_installed.content | default('') | b64decode) != _pinspect_want }}"

- name: Copy the wheelhouse (only to install from it)
  ansible.builtin.copy:
    src: "{{ pinspect_wheelhouses }}/{{ ansible_facts.architecture }}/"
    dest: "{{ _pinspect_wheelhouse }}/"
    mode: "0644"
  when: _pinspect_install

- name: Install or upgrade pinspect (deploy/install.sh --wheelhouse, offline)
  ansible.builtin.command:
    argv: "{{ ['bash', _pinspect_kit + '/install.sh', '--wheelhouse', _pinspect_wheelhouse, '--extras', pinspect_extras,
               '--prefix', pinspect_prefix]
              + (['--journald'] if pinspect_journald | bool else [])
              + (['--destdir', pinspect_destdir] if pinspect_destdir else []) }}"
  when: _pinspect_install
  notify: restart pinspect

- name: Remember what the venv was installed from
  ansible.builtin.copy:
    content: "{{ _pinspect_want }}"
    dest: "{{ _pinspect_marker }}"
    mode: "0644"

- name: Write the device config from the inventory (validated on the box first)
  ansible.builtin.template:
    src: pinspect.yaml.j2
    dest: "{{ _pinspect_config }}"
    mode: "0640"
    group: "{{ pinspect_user if _pinspect_systemd else omit }}"
    validate: "{{ _pinspect_python }} -m service.cli run --validate-config --config %s"
  notify: restart pinspect

- name: The unit's IP filter from the config (deploy/ip_filter.py)
  ansible.builtin.command:
    argv: ["{{ _pinspect_python }}", "{{ _pinspect_kit }}/ip_filter.py", "{{ _pinspect_config }}"]
  register: _pinspect_ip_filter_text
  changed_when: false

- name: Write the unit's IP filter drop-in
  ansible.builtin.copy:
    content: "{{ _pinspect_ip_filter_text.stdout }}\n"
    dest: "{{ _pinspect_ip_filter }}"
    mode: "0644"
  notify: restart pinspect

- name: Restart the daemon now if anything changed
  ansible.builtin.meta: flush_handlers

- name: Keep the daemon enabled and running (systemd)
  ansible.builtin.systemd_service:
    name: pinspect.service
    enabled: true
    state: started
  when: _pinspect_systemd

- name: Keep the daemon running (start-stop-daemon)
  ansible.builtin.include_tasks: start_stop_daemon.yml
  vars:
    _pinspect_action: start
  when: not _pinspect_systemd
