# core/: the take model, take files, signal blocks and the fill. No libuv, no clock, no logging.
core_lib = static_library('tf_core',
  'tf_buf.c', 'take.c', 'trc.c', 'c3d.c',
  'signal.c', 'dtw.c', 'geom.c',
  'fill.c', 'fill_base.c', 'fill_paper.c', 'fill_solo.c', 'fill_auto.c', 'eval.c',
  'ring.c', 'spans.c', 'release.c',
  dependencies : [protocol_dep, m_dep])
core_inc = include_directories('.')
core_dep = declare_dependency(link_with : core_lib, include_directories : core_inc,
  dependencies : [protocol_dep, m_dep])
