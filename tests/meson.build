# Tests: unit (cmocka), fuzz (corpora replayed as plain tests), integration (real processes
# on loopback). Each suite is selectable: meson test --suite unit.
test_env = environment()
test_env.set('TF_TESTDATA', meson.current_source_dir() / 'data')
test_env.set('TF_SHARED_DATA', meson.project_source_root() / '..' / 'shared' / 'data')
test_env.set('TAKEFILL', takefill_exe.full_path())
test_env.set('TAKEFILLD', takefilld_exe.full_path())

if fuzzing
  # The libFuzzer build holds the fuzz targets only.
  subdir('fuzz')
  subdir_done()
endif

unit_tests = {
  'take' : core_dep,
  'sdk2' : protocol_dep,
  'tkfl' : protocol_dep,
  'trc' : core_dep,
  'c3d' : core_dep,
  'signal' : core_dep,
  'dtw' : core_dep,
  'geom' : core_dep,
  'fill_base' : core_dep,
  'fill_paper' : core_dep,
  'fill_solo' : core_dep,
  'eval' : core_dep,
  'ring' : core_dep,
  'spans' : core_dep,
  'release' : core_dep,
  'config' : config_dep,
}
unit_tests += {'names' : [core_dep, config_dep]}
foreach name, dep : unit_tests
  exe = executable('test_' + name, 'unit' / 'test_' + name + '.c',
    dependencies : [dep, cmocka_dep])
  test(name, exe, suite : 'unit', env : test_env, timeout : 120)
endforeach

subdir('fuzz')

python = find_program('python3', required : false)
if python.found()
  integration_tests = ['replay_record', 'fill_eval', 'daemon_ingest', 'daemon_fanout',
    'daemon_control', 'daemon_systemd', 'daemon_fill', 'faults', 'soak']
  foreach name : integration_tests
    test(name, python, args : [meson.current_source_dir() / 'integration' / 'test_' + name + '.py'],
      suite : 'integration', env : test_env, timeout : 300, is_parallel : false,
      depends : [takefill_exe, takefilld_exe])
  endforeach
endif
