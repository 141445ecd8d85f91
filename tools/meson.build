# The takefill command: one binary, one source file per subcommand.
takefill_exe = executable('takefill',
  'takefill.c', 'cli.c', 'cmd_info.c', 'cmd_convert.c', 'cmd_replay.c', 'cmd_record.c',
  'cmd_bench.c', 'cmd_fill.c', 'cmd_eval.c', 'bench_match.c',
  'cmd_status.c', 'cmd_probe.c',
  include_directories : version_inc,
  dependencies : [core_dep, net_dep, cjson_dep],
  install : true)
