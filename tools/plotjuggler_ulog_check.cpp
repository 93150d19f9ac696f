// Runs PlotJuggler's own ULog parser (plotjuggler_plugins/DataLoadULog/ulog_parser.cpp, built
// standalone) on a file and prints what PlotJuggler would plot, for tools/check_ulog_readers.py:
//   TS <topic> <samples>      F <topic><field> <n> <first> <last>
//   P <name> <value>          I <key> <value>           L <logged messages>
// Build: see check_ulog_readers.py (g++ -std=c++17, an empty QDebug header stands in for Qt's).
#include "ulog_parser.h"

#include <cstdio>
#include <fstream>
#include <iterator>
#include <vector>

int main(int argc, char** argv)
{
  if (argc != 2)
  {
    std::fprintf(stderr, "usage: %s FILE.ulg\n", argv[0]);
    return 2;
  }
  std::ifstream in(argv[1], std::ios::binary);
  std::vector<char> bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  try
  {
    ULogParser::DataStream stream(bytes.data(), bytes.size());
    ULogParser parser(stream);
    for (const auto& [name, series] : parser.getTimeseriesMap())
    {
      std::printf("TS %s %zu\n", name.c_str(), series.timestamps.size());
      for (const auto& [field, values] : series.data)
      {
        if (values.empty())
          continue;
        std::printf("F %s%s %zu %.9g %.9g\n", name.c_str(), field.c_str(), values.size(), values.front(),
                    values.back());
      }
    }
    for (const auto& p : parser.getParameters())
    {
      const double value = p.val_type == ULogParser::FLOAT ? p.value.val_real : p.value.val_int;
      std::printf("P %s %.9g\n", p.name.c_str(), value);
    }
    for (const auto& [key, value] : parser.getInfo())
      std::printf("I %s %s\n", key.c_str(), value.c_str());
    std::printf("L %zu\n", parser.getLogs().size());
  }
  catch (const std::exception& e)
  {
    std::fprintf(stderr, "PlotJuggler's parser rejected the file: %s\n", e.what());
    return 1;
  }
  return 0;
}
