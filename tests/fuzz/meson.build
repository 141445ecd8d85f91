# Fuzz targets. With -Dfuzz=true (clang) each is a libFuzzer binary; otherwise each links
# replay_main.c and replays its corpus as an ordinary test.
fuzz_targets = {
  'frame' : protocol_dep,
  'tkfl' : protocol_dep,
  'dgram' : protocol_dep,
  'trc' : core_dep,
  'c3d' : core_dep,
  'spans' : core_dep,
  'release' : core_dep,
  'config' : config_dep,
  'ctlreq' : ctlreq_dep,
}
foreach name, dep : fuzz_targets
  src = 'fuzz_' + name + '.c'
  if fuzzing
    executable('fuzz_' + name, src, dependencies : dep, link_args : ['-fsanitize=fuzzer'])
  else
    exe = executable('fuzz_' + name + '_replay', src, 'replay_main.c', dependencies : dep)
    test('fuzz_' + name, exe, args : [meson.current_source_dir() / 'corpus' / name],
      suite : 'fuzz', timeout : 300)
  endif
endforeach
