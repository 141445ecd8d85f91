# config/: the takefill.json schema (one table), its parser, printer and overrides. Depends
# on cJSON and on protocol/ for the error codes and the stream's name limits, nothing else.
config_lib = static_library('tf_config', 'config.c',
  dependencies : [cjson_dep, protocol_dep])
config_inc = include_directories('.')
# tf_config.h includes cJSON.h, so users get cJSON with it.
config_dep = declare_dependency(link_with : config_lib, include_directories : config_inc,
  dependencies : [cjson_dep, protocol_dep])
