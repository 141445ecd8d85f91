# The takefill command: one binary, one source file per subcommand.
takefill_exe = executable('takefill',
  'takefill.c', 'cli.c', 'cmd_info.c', 'cmd_convert.c', 'cmd_replay.c', 'cmd_record.c',
  'cmd_bench.c', 'net.c',
  include_directories : version_inc,
  dependencies : [core_dep, uv_dep, cjson_dep],
  install : true)
