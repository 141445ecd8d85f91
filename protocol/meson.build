# protocol/: pure functions over byte buffers; libc only.
protocol_lib = static_library('tf_protocol',
  'tf_error.c', 'sdk2.c', 'tkfl.c')
protocol_inc = include_directories('.')
protocol_dep = declare_dependency(link_with : protocol_lib, include_directories : protocol_inc)
