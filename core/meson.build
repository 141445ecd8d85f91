# core/: the take model, take files and (later) the fill. No libuv, no clock, no logging.
core_lib = static_library('tf_core',
  'tf_buf.c', 'take.c', 'trc.c', 'c3d.c',
  dependencies : [protocol_dep, m_dep])
core_inc = include_directories('.')
core_dep = declare_dependency(link_with : core_lib, include_directories : core_inc,
  dependencies : [protocol_dep, m_dep])
