project('takefill', 'c',
  version : '0.1.0',
  license : 'MIT',
  meson_version : '>= 0.63',
  default_options : ['c_std=c11', 'warning_level=3', 'buildtype=debugoptimized'])

cc = meson.get_compiler('c')
add_project_arguments('-D_POSIX_C_SOURCE=200809L', '-D_DEFAULT_SOURCE',
  cc.get_supported_arguments([
    '-Wshadow', '-Wstrict-prototypes', '-Wmissing-prototypes', '-Wvla', '-Wformat=2',
    '-Wundef', '-Wpointer-arith', '-Wcast-qual', '-Wwrite-strings', '-Wno-unused-parameter',
  ]),
  language : 'c')

fuzzing = get_option('fuzz')
if fuzzing
  # libFuzzer build (clang only): every library is instrumented, fuzz targets link the
  # fuzzer's own main().
  add_project_arguments('-fsanitize=fuzzer-no-link', language : 'c')
endif

m_dep = cc.find_library('m', required : false)
uv_dep = dependency('libuv', version : '>= 1.40')
cjson_dep = dependency('libcjson')
cmocka_dep = dependency('cmocka', required : get_option('tests'))

conf = configuration_data()
conf.set_quoted('TF_VERSION', meson.project_version())
configure_file(output : 'tf_version.h', configuration : conf)
version_inc = include_directories('.')

subdir('protocol')
subdir('core')
subdir('config')
subdir('daemon')
subdir('tools')
if get_option('tests')
  subdir('tests')
endif
