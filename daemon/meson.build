# daemon/: libuv code. tf_net (TKFL connections, refcounted buffers, SDK2 datagrams,
# addresses) is shared by takefilld and the takefill command's replay and record.
net_lib = static_library('tf_net', 'net.c', dependencies : [protocol_dep, uv_dep])
net_dep = declare_dependency(link_with : net_lib, include_directories : include_directories('.'),
  dependencies : [protocol_dep, uv_dep])

# The control request parser is pure (cJSON only): the fuzz target links it too.
ctlreq_lib = static_library('tf_ctlreq', 'ctlreq.c', dependencies : cjson_dep)
ctlreq_dep = declare_dependency(link_with : ctlreq_lib,
  include_directories : include_directories('.'), dependencies : cjson_dep)

takefilld_exe = executable('takefilld',
  'main.c', 'daemon.c', 'upstream.c', 'downstream.c', 'relay.c', 'control.c', 'notify.c',
  'dlog.c', 'fill.c',
  include_directories : version_inc,
  dependencies : [core_dep, net_dep, config_dep, ctlreq_dep, cjson_dep, m_dep],
  install : true, install_dir : get_option('sbindir'))
