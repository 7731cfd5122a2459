cmake_minimum_required(VERSION 3.16)
project(kmz_protocol C)

set(CMAKE_C_STANDARD 99)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)
add_compile_options(-Wall -Wextra -Wpedantic -Wshadow -Wconversion -Werror)

add_library(kmz_protocol src/crc.c src/cobs.c src/frame.c src/storage.c src/board.c src/heading.c)
target_include_directories(kmz_protocol PUBLIC include)

enable_testing()
add_executable(test_vectors tests/test_vectors.c)
target_link_libraries(test_vectors kmz_protocol)
add_test(NAME vectors COMMAND test_vectors ${CMAKE_CURRENT_SOURCE_DIR}/../vectors)
add_executable(test_heading tests/test_heading.c)
target_link_libraries(test_heading kmz_protocol m)
add_test(NAME heading COMMAND test_heading ${CMAKE_CURRENT_SOURCE_DIR}/../vectors)

if(UNIX)
  add_executable(kmz_sim_board host/sim_board.c)
  target_link_libraries(kmz_sim_board kmz_protocol m)
endif()
